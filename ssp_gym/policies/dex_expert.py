"""DEX's non-parametric expert ``pi_e``: a kernel regression over the nearest demonstration
states (:class:`DemoExpert`, a KD-tree over every demonstration state) and the per-update
demonstration minibatch of the original med-air/DEX (:class:`DemoBatchSampler`); see
:mod:`ssp_gym.policies.dex` for where each is used."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.policies.base import flat_state
from ssp_gym.policies.demos import Demonstrations

__all__ = ["DemoBatchSampler", "DemoExpert", "knn_regression"]


class DemoExpert:
    """DEX's non-parametric expert over demonstration state-action pairs.

    Args:
        states: demonstration states ``(N, d)`` (``[observation, desired_goal]``).
        actions: their actions ``(N, m)``.
        k: neighbours used (the paper and DEX: 5; capped at ``N``).
        mean, std: normalisation of the states (default: the statistics of ``states``, std
            floored at 1e-6); distances are taken between normalised states.
    """

    def __init__(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        k: int = 5,
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
    ) -> None:
        s = np.asarray(states, dtype=np.float64)
        a = np.asarray(actions, dtype=np.float64)
        if s.ndim != 2 or a.ndim != 2 or s.shape[0] != a.shape[0] or s.shape[0] == 0:
            raise ValueError(
                f"states (N, d) and actions (N, m) must have the same N >= 1, got {s.shape} "
                f"and {a.shape}"
            )
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(a))):
            raise ValueError("demonstration states and actions must be finite")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.mean = s.mean(axis=0) if mean is None else np.asarray(mean, dtype=np.float64)
        self.std = (np.maximum(s.std(axis=0), 1e-6) if std is None
                    else np.asarray(std, dtype=np.float64))
        if self.mean.shape != (s.shape[1],) or self.std.shape != (s.shape[1],) or np.any(
            self.std <= 0
        ):
            raise ValueError(f"mean and std must be ({s.shape[1]},) with std > 0")
        self.k = min(int(k), s.shape[0])
        self.actions = a
        # sliding-midpoint splits without shrinking the boxes to the data, and leaves of 64
        # points: the same exact neighbours, found 1.2 to 2.8x faster for these 16- to 18-D
        # demonstration states than with the default median splits, and a further 1.1 to 2x
        # faster than with 16-point leaves for queries away from the demonstrations, where a
        # training run's queries spend most of their time (benchmarks/bench_dex.py --knn)
        self.tree = cKDTree((s - self.mean) / self.std, leafsize=64, balanced_tree=False,
                            compact_nodes=False)

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, k: int = 5) -> DemoExpert:
        """The expert over every step of ``demos``, normalised with their statistics."""
        obs, actions = demos.pairs()
        mean, std = demos.obs_stats()
        return cls(flat_state(obs), actions, k, mean, std)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Expert actions ``(B, m)`` for states ``(B, d)`` (or ``(m,)`` for one ``(d,)``)."""
        s = np.asarray(states, dtype=np.float64)
        single = s.ndim == 1
        s = np.atleast_2d(s)
        if s.shape[1] != self.mean.shape[0]:
            raise ValueError(f"states must have {self.mean.shape[0]} entries, got {s.shape[1]}")
        dist, idx = self.tree.query((s - self.mean) / self.std, k=self.k)
        dist = dist.reshape(s.shape[0], self.k)
        idx = idx.reshape(s.shape[0], self.k)
        # exp(-d_i) / sum_j exp(-d_j), shifted by the nearest distance for stability.
        w = np.exp(-(dist - dist[:, :1]))
        w /= w.sum(axis=1, keepdims=True)
        out = np.einsum("bk,bkm->bm", w, self.actions[idx])
        return out[0] if single else out


def knn_regression(queries: torch.Tensor, states: torch.Tensor, actions: torch.Tensor,
                   k: int) -> torch.Tensor:
    """DEX's kernel regression ``(B, m)`` of ``actions (M, m)`` over the ``k`` states of
    ``states (M, d)`` nearest to each of ``queries (B, d)`` (exact brute-force distances),
    weighted ``exp(-d_i) / sum_j exp(-d_j)``. A leading batch dimension on all three
    (``(b, B, d)``, ``(b, M, d)``, ``(b, M, m)``) does ``b`` independent regressions at once."""
    k = min(int(k), states.shape[-2])
    dist = torch.cdist(queries, states)
    near, idx = dist.topk(k, dim=-1, largest=False)
    w = torch.softmax(-near, dim=-1)
    if queries.ndim == 2:
        return torch.bmm(w.unsqueeze(1), actions[idx]).squeeze(1)
    rows = torch.arange(actions.shape[0], device=actions.device).view(-1, 1, 1)
    return torch.einsum("bqk,bqkm->bqm", w, actions[rows, idx])


class DemoBatchSampler:
    """Minibatches of demonstration transitions for DEX's in-minibatch expert.

    Every call draws transitions uniformly over all demonstration steps (from numpy's global
    generator, as SB3's buffers do, so a resumed run restores it) and relabels their goal with
    probability ``1 - 1 / (1 + n_sampled_goal)`` with the achieved goal of a later step of the
    same demonstration (HER "future", as the original samples its demonstration buffer). States
    are ``[observation, desired_goal]`` standardised with ``mean``/``std`` and clipped to
    ``+-clip``, exactly as :class:`~ssp_gym.policies.networks.NormalizedGoalExtractor` feeds
    the networks.

    Args:
        demos: the demonstrations.
        mean, std: the state normalisation ``(d,)``.
        n_sampled_goal: HER goals per transition (4).
        clip: clip of the standardised entries.
        device: where the minibatches are returned (the learner's device).
    """

    def __init__(self, demos: Demonstrations, mean: np.ndarray, std: np.ndarray,
                 n_sampled_goal: int = 4, clip: float = 5.0, device: DeviceSpec = "cpu"
                 ) -> None:
        dev = resolve_device(device)
        if n_sampled_goal < 0:
            raise ValueError(f"n_sampled_goal must be >= 0, got {n_sampled_goal}")
        obs, ag, actions, next_actions, ep_end, step = [], [], [], [], [], []
        start = 0
        for ep in demos.episodes:
            T = ep.actions.shape[0]
            obs.append(ep.obs["observation"])  # T + 1 rows, flattened below with offsets
            ag.append(ep.obs["achieved_goal"])
            actions.append(ep.actions)
            next_actions.append(np.concatenate([ep.actions[1:], ep.actions[-1:]]))
            ep_end.append(np.full(T, start + T))  # index of the episode's final row
            step.append(start + np.arange(T))
            start += T + 1
        d_obs = demos.episodes[0].obs["observation"].shape[1]
        mean = np.asarray(mean, dtype=np.float64)
        std = np.asarray(std, dtype=np.float64)
        z_obs = np.clip((np.concatenate(obs) - mean[:d_obs]) / std[:d_obs], -clip, clip)
        self._z_obs = torch.as_tensor(z_obs, dtype=torch.float32, device=dev)
        self._goal_rows = np.concatenate(ag).astype(np.float64)
        self._goal_mean, self._goal_std = mean[d_obs:], std[d_obs:]
        self._clip = float(clip)
        self._desired = np.concatenate([e.obs["desired_goal"] for e in demos.episodes])
        self._row = np.concatenate(step)  # row of each transition's state
        self._end = np.concatenate(ep_end)
        self._actions = torch.as_tensor(np.clip(np.concatenate(actions), -1, 1),
                                        dtype=torch.float32, device=dev)
        self._next_actions = torch.as_tensor(np.clip(np.concatenate(next_actions), -1, 1),
                                             dtype=torch.float32, device=dev)
        self.device = dev
        self.her_ratio = 1.0 - 1.0 / (1.0 + n_sampled_goal)
        self.size = int(self._row.shape[0])

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        """``(states, actions, next_states, next_actions)`` of ``batch_size`` transitions."""
        i = np.random.randint(0, self.size, size=batch_size)
        row = self._row[i]
        goal = self._desired[row].astype(np.float64)
        her = np.random.uniform(size=batch_size) < self.her_ratio
        if her.any():
            # a later achieved goal of the same demonstration: rows row+1 .. end
            lo, hi = row[her] + 1, self._end[i[her]] + 1
            goal[her] = self._goal_rows[np.random.randint(lo, hi)]
        z_goal = torch.as_tensor(
            np.clip((goal - self._goal_mean) / self._goal_std, -self._clip, self._clip),
            dtype=torch.float32, device=self.device)
        rows = torch.as_tensor(row, device=self.device)
        picked = torch.as_tensor(i, device=self.device)
        states = torch.cat([self._z_obs[rows], z_goal], dim=1)
        next_states = torch.cat([self._z_obs[rows + 1], z_goal], dim=1)
        return states, self._actions[picked], next_states, self._next_actions[picked]


