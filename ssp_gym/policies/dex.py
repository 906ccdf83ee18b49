"""DEX: demonstration-guided DDPG (Huang et al. 2023, the paper's "Demonstration-guided RL").

DDPG with hindsight experience replay whose critic target and actor objective both carry the
distance to a non-parametric expert ``pi_e``:

    y = r + gamma (1 - done) [Q'(s', pi'(s')) - lambda D(pi'(s'), pi_e(s'))]
    J(pi) = E[Q(s, pi(s)) - lambda D(pi(s), pi_e(s))],      D(a, b) = ||a - b||^2 / dim(a)

with ``lambda`` the auxiliary weight (5). ``pi_e`` (:class:`DemoExpert`) is a kernel regression
over the ``k = 5`` nearest demonstration states in the normalised ``[observation, desired_goal]``
space (a ``scipy`` ``cKDTree``):

    pi_e(s) = sum_i exp(-||s - s_i||) a_i / sum_i exp(-||s - s_i||).

The expert is evaluated on the (HER-relabelled) states of each minibatch. Where its neighbours
come from is ``expert_neighbours``:

- ``"all"`` (default): from every demonstration state (a KD-tree, :class:`DemoExpert`): exact
  neighbours; each query searches the whole demonstration set, about a third of an update's
  time once the policy explores away from the demonstrations. The minibatch's rows that HER
  did not relabel keep their expert actions in the replay buffer (:class:`DEXReplayBuffer`),
  so only the relabelled rows and the new real ones are searched: the same numbers, fewer
  searches.
- ``"minibatch"`` (as the original med-air/DEX does): from a minibatch of demonstration
  transitions sampled (and HER-relabelled, strategy "future") for every update, the same size as
  the replay minibatch; ``pi_e(s')`` uses the demonstrations' next states and next actions.
  Exact brute-force distances over ``batch x batch`` pairs, cheap next to the networks. It is
  not the default because 128 demonstration states are too coarse a neighbourhood for
  PegTransfer's grasp: at 100k env steps DEX never grasps the block with it (at 40 and at 100
  updates per episode), and grasps and places it with ``"all"`` (README "Measured").

The schedule is the original's: after each collected episode (``episode_steps``, 100 steps per
env), ``updates_per_episode`` gradient updates (40) per collected episode, i.e. 0.4 updates per
env step; ``train_freq`` and ``gradient_steps`` override it (SB3's meaning). On NeedlePick that
schedule often leaves the carried needle 3 to 6 mm from the goal (success: within 5 mm): near the
goal the expert term returns the zero action of a demonstration holding still at its own goal a
few millimetres away, and the actor stops there too. With 100 updates per episode the same seeds
end within 5 mm more often, so the full profile trains NeedlePick at 100
(``benchmarks/full.toml``, README "Measured"). The replay buffer is prefilled with the
demonstrations themselves (``prefill_demos``). Under a safety filter the
buffer keeps the agent's nominal action, or the applied one (:class:`AppliedActionMixin`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from scipy.spatial import cKDTree
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.type_aliases import (
    DictReplayBufferSamples,
    TrainFreq,
    TrainFrequencyUnit,
)
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.her import HerReplayBuffer

from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.policies.base import OBS_KEYS, flat_state
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.networks import NormalizedGoalExtractor
from ssp_gym.validation import check_annotated

__all__ = ["DEX", "AppliedActionMixin", "DEXReplayBuffer", "DemoBatchSampler", "DemoExpert",
           "knn_regression", "prefill_her_buffer"]


class AppliedActionMixin:
    """Choose which action an off-policy algorithm's buffer keeps when it learns under a
    :class:`~ssp_gym.wrappers.SafetyFilterWrapper`: the agent's nominal one or the one the
    filter applied (``info["safety"]["action"]``). Without a filter nothing changes. Mix in
    before the SB3 off-policy class. With ``"applied"`` it is the algorithm-level counterpart
    of :class:`ssp_gym.wrappers.SafeHerReplayBuffer` (same conversion,
    :func:`ssp_gym.wrappers.sb3.to_policy_scale`), for algorithms such as :class:`DEX` that
    manage their own buffer.

    :attr:`store_action` (set with :meth:`set_store_action`):

    - ``"nominal"`` (default): the filter is part of the environment the agent learns. The
      transition ``(s, a_nominal, s')`` is Markov (the filter is a function of the state and the
      nominal), and the critic is fitted on exactly the actions the actor proposes.
    - ``"applied"``: each replayed transition is one the plant's dynamics produced from the
      stored action, so the critic learns ``Q(s, a_applied)``. Near a wall or a zone the filter
      maps a whole region of nominal actions onto a few applied ones, so the critic never sees
      the nominal actions the actor proposes there and extrapolates to them. An actor that
      maximises that extrapolation can settle on pushing into a wall: SAC+HER trained 20k steps
      under the filter on NeedleReach with its cylinder reached the goal in 0.00 of 20 held-out
      episodes with ``"applied"`` (it pressed into a workspace corner) and 0.95 with
      ``"nominal"`` (bare: 1.00, colliding); DEX reached 1.00 with either (README "Measured").
    """

    #: ``"nominal"`` or ``"applied"`` (class docstring); set it with :meth:`set_store_action`.
    store_action: str = "nominal"

    def set_store_action(self, store: str) -> None:
        """Choose which action the buffer keeps under a filter (class docstring)."""
        from ssp_gym.wrappers.sb3 import STORE_MODES

        if store not in STORE_MODES:
            raise ValueError(f"store_action must be one of {STORE_MODES}, got {store!r}")
        self.store_action = store

    def _store_transition(self, replay_buffer: Any, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
                          ) -> None:
        from ssp_gym.wrappers.sb3 import to_policy_scale

        space = self.action_space  # type: ignore[attr-defined]
        for i, info in enumerate(infos if self.store_action == "applied" else ()):
            safety = info.get("safety")
            if isinstance(safety, dict) and "action" in safety:
                buffer_action = buffer_action.copy()
                applied = np.asarray(safety["action"], dtype=np.float64).reshape(-1)
                buffer_action[i] = to_policy_scale(applied, space.low, space.high)
        super()._store_transition(  # type: ignore[misc]
            replay_buffer, buffer_action, new_obs, reward, dones, infos
        )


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


class DEXReplayBuffer(HerReplayBuffer):
    """SB3's ``HerReplayBuffer`` with a cache of the expert's actions at its real transitions.

    A minibatch row that HER did not relabel is a stored transition with its own goal, so the
    expert's actions at its state and next state (``pi_e(s)``, ``pi_e(s')``) never change
    while the transition stays in the buffer. :meth:`sample` records which rows those are
    (:attr:`last_real`), :class:`DEX` looks their expert actions up in :attr:`expert_cache` and
    computes only the missing ones, and :meth:`add` forgets a row's entry when the ring buffer
    overwrites it (a restored training state clears the cache: :meth:`reset_expert_cache`).
    The draws (indices, relabelled goals, random numbers) are SB3's and the cached numbers are
    the ones the expert returns, so a training run is the same, bit for bit, as with SB3's
    buffer, only faster (about a fifth of the rows of a minibatch are real at SB3's
    ``n_sampled_goal=4``).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        #: ``(buffer_size, n_envs, 2, m)`` expert actions at the state and next state of each
        #: stored transition, allocated on first use; valid where :attr:`expert_cached` is set.
        self.expert_cache: np.ndarray | None = None
        self.expert_cached = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        #: ``(batch_indices, env_indices)`` of the real rows of the last minibatch (they come
        #: first in it), or ``None``; :class:`DEX` takes and clears it.
        self.last_real: tuple[np.ndarray, np.ndarray] | None = None

    def reset_expert_cache(self) -> None:
        """Forget every cached expert action (after the buffer's arrays were replaced)."""
        self.expert_cached[:] = False
        self.last_real = None

    def add(self, obs: dict[str, np.ndarray], next_obs: dict[str, np.ndarray],
            action: np.ndarray, reward: np.ndarray, done: np.ndarray,
            infos: list[dict[str, Any]]) -> None:
        self.expert_cached[self.pos] = False  # the row about to be written
        super().add(obs, next_obs, action, reward, done, infos)

    def _get_real_samples(self, batch_indices: np.ndarray, env_indices: np.ndarray,
                          env: Any = None) -> Any:
        self.last_real = (batch_indices, env_indices)
        return super()._get_real_samples(batch_indices, env_indices, env)

    def sample(self, batch_size: int, env: Any = None) -> DictReplayBufferSamples:
        """SB3's ``HerReplayBuffer.sample``, the same draws and the same numbers, gathered in
        one pass: each array is indexed once for the real and the relabelled rows together and
        turned into a tensor without another copy, instead of two gathers, two tensor copies
        and a concatenation per array (about half of SB3's time at a 128-row minibatch).
        With a ``VecNormalize`` env or ``copy_info_dict`` it is SB3's own."""
        is_valid = self.ep_length > 0
        if env is not None or self.copy_info_dict or not np.any(is_valid):
            return super().sample(batch_size, env)
        sampled = np.random.choice(np.flatnonzero(is_valid), size=batch_size, replace=True)
        batch_idx, env_idx = np.unravel_index(sampled, is_valid.shape)
        n_virtual = int(self.her_ratio * batch_size)
        real_b, real_e = batch_idx[n_virtual:], env_idx[n_virtual:]
        self.last_real = (real_b, real_e)
        new_goals = self._sample_goals(batch_idx[:n_virtual], env_idx[:n_virtual])
        # the real rows first, then the relabelled ones (SB3's order)
        rows = np.concatenate([real_b, batch_idx[:n_virtual]])
        cols = np.concatenate([real_e, env_idx[:n_virtual]])
        n_real = real_b.shape[0]
        obs = {k: v[rows, cols] for k, v in self.observations.items()}
        next_obs = {k: v[rows, cols] for k, v in self.next_observations.items()}
        obs["desired_goal"][n_real:] = new_goals
        next_obs["desired_goal"][n_real:] = new_goals
        assert self.env is not None, "HerReplayBuffer needs its VecEnv to compute rewards"
        virtual_rewards = self.env.env_method(
            "compute_reward", next_obs["achieved_goal"][n_real:], obs["desired_goal"][n_real:],
            [{} for _ in range(n_virtual)], indices=[0])[0].astype(np.float32)
        rewards = np.concatenate([self.rewards[real_b, real_e].reshape(-1, 1),
                                  virtual_rewards.reshape(-1, 1)])
        dones = (self.dones[rows, cols] * (1 - self.timeouts[rows, cols])).reshape(-1, 1)
        device = self.device

        def tensor(a: np.ndarray) -> torch.Tensor:  # a is a fresh array: no copy needed
            return torch.from_numpy(a).to(device)

        return DictReplayBufferSamples(
            observations={k: tensor(v) for k, v in obs.items()},
            actions=tensor(self.actions[rows, cols]),
            next_observations={k: tensor(v) for k, v in next_obs.items()},
            dones=tensor(dones),
            rewards=tensor(rewards),
        )


def prefill_her_buffer(buffer: HerReplayBuffer, demos: Demonstrations, env: Any) -> int:
    """Add every demonstration step to a HER buffer; returns the steps added.

    Rewards are recomputed with ``env.compute_reward``; each demonstration ends as a time-limit
    truncation (bootstrapped, as the env's own episodes are). A buffer of ``n`` envs takes the
    demonstrations ``n`` at a time, one per env column, grouped by length; a group left short
    is filled up with the first demonstrations of that length (so a few are stored twice).
    """
    n = buffer.n_envs
    by_length: dict[int, list[Any]] = {}
    for ep in demos.episodes:
        by_length.setdefault(int(ep.actions.shape[0]), []).append(ep)
    added = 0
    for T, eps in by_length.items():
        for g in range(0, len(eps), n):
            group = [eps[(g + j) % len(eps)] for j in range(n)]
            rewards = [np.asarray(env.env_method(
                "compute_reward", ep.obs["achieved_goal"][1:], ep.obs["desired_goal"][1:],
                None, indices=[0])[0]) for ep in group]
            for t in range(T):
                last = t == T - 1
                buffer.add(
                    {k: np.stack([ep.obs[k][t] for ep in group]) for k in group[0].obs},
                    {k: np.stack([ep.obs[k][t + 1] for ep in group]) for k in group[0].obs},
                    np.clip(np.stack([ep.actions[t] for ep in group]), -1.0, 1.0),
                    np.array([r[t] for r in rewards]),
                    np.full(n, last),
                    [{"TimeLimit.truncated": True} if last else {} for _ in range(n)],
                )
                added += n
    return added


def _fused_adam_kwargs(device: torch.device) -> dict[str, Any]:
    """``{"fused": True}`` where this torch has a fused Adam on ``device``, else
    ``{"foreach": True}``."""
    try:
        torch.optim.Adam([torch.zeros(1, device=device, requires_grad=True)], fused=True)
    except (RuntimeError, TypeError, ValueError):
        return {"foreach": True}
    return {"fused": True}


def _episode_steps(env: Any) -> int:
    spec = getattr(env, "spec", None)
    if spec is None and hasattr(env, "get_attr"):
        spec = env.get_attr("spec", [0])[0]
    steps = getattr(spec, "max_episode_steps", None)
    return int(steps) if steps else 100


class DEX(AppliedActionMixin, TD3):
    """Demonstration-guided DDPG with HER (see the module docstring); an SB3 off-policy
    algorithm (``learn``, ``predict``, callbacks and TensorBoard as for SB3's ``DDPG``).

    Args:
        env: a goal-dict env (an SSP task) or a ``VecEnv`` of them.
        demos: the demonstrations (expert regression and buffer prefill).
        aux_weight: ``lambda``, weight of the distance to the expert (DEX: 5).
        k: neighbours of the expert (5).
        expert_neighbours: ``"all"`` (among every demonstration state, default) or
            ``"minibatch"`` (the original's: among a demonstration minibatch sampled per
            update).
        prefill_demos: put the demonstrations into the replay buffer before learning.
        learning_rate: actor and critic learning rate (1e-3).
        buffer_size: replay capacity (1e5).
        learning_starts: env steps before the first update.
        batch_size: minibatch (128), of replay and of demonstration transitions.
        tau: Polyak rate (0.005).
        gamma: discount (0.99).
        action_noise_std: std of the Gaussian exploration noise (0.1).
        n_sampled_goal: HER goals per transition (4, strategy "future").
        net_arch: hidden widths of actor and critic (three 256-unit layers).
        updates_per_episode: gradient updates per collected episode (the original: 40).
        episode_steps: steps of an episode (default: the env's time limit, else 100).
        train_freq, gradient_steps: as in SB3; default (``None`` for both): the episode
            schedule above.
        policy_kwargs: more policy arguments (merged over the defaults; the optimiser is a
            fused Adam where torch has one on the device).
        tensorboard_log, verbose, seed: as in SB3.
        device: where the networks train: ``"auto"`` (CUDA, else MPS, else the CPU) or a
            device (:func:`~ssp_gym.devices.resolve_device`; SB3's own ``"auto"`` never picks
            MPS). The expert's neighbour search and the replay buffer stay in numpy on the CPU;
            a seed reproduces a CPU run bit for bit, a GPU run statistically
            (:mod:`ssp_gym.devices`).
    """

    def __init__(
        self,
        env: Any,
        demos: Demonstrations,
        *,
        aux_weight: float = 5.0,
        k: int = 5,
        expert_neighbours: str = "all",
        prefill_demos: bool = True,
        learning_rate: float = 1e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 100,
        batch_size: int = 128,
        tau: float = 0.005,
        gamma: float = 0.99,
        action_noise_std: float = 0.1,
        n_sampled_goal: int = 4,
        net_arch: Sequence[int] = (256, 256, 256),
        updates_per_episode: float = 40.0,
        episode_steps: int | None = None,
        train_freq: int | None = None,
        gradient_steps: int | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: DeviceSpec = "auto",
    ) -> None:
        check_annotated(DEX.__init__, locals())  # strict types: True is no buffer size
        device = resolve_device(device)
        if not aux_weight >= 0:
            raise ValueError(f"aux_weight must be >= 0, got {aux_weight}")
        if not action_noise_std >= 0:
            raise ValueError(f"action_noise_std must be >= 0, got {action_noise_std}")
        if expert_neighbours not in ("minibatch", "all"):
            raise ValueError(
                f"expert_neighbours must be 'minibatch' or 'all', got {expert_neighbours!r}")
        if not updates_per_episode > 0:
            raise ValueError(f"updates_per_episode must be > 0, got {updates_per_episode}")
        if episode_steps is not None and episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        n_envs = int(getattr(env, "num_envs", 1))
        ep_steps = int(episode_steps) if episode_steps is not None else _episode_steps(env)
        # The original's schedule (train_freq/gradient_steps None): collect one episode per env
        # (episode_steps steps), then updates_per_episode updates per collected episode; the
        # last round is cut at the budget (collect_rollouts) and train() turns the collected
        # transitions into updates (gradient_steps=-1: SB3 passes their number).
        self._rounds = train_freq is None and gradient_steps is None
        if train_freq is None:
            train_freq = ep_steps
        if gradient_steps is None:
            gradient_steps = -1 if self._rounds else max(
                1, round(updates_per_episode * n_envs * train_freq / ep_steps))
        self._updates_per_transition = float(updates_per_episode) / ep_steps
        self._update_carry = 0.0
        self.updates_per_episode = float(updates_per_episode)
        self.expert_neighbours = expert_neighbours
        self.aux_weight = float(aux_weight)
        self.k = int(k)
        # the KD-tree over every demonstration state only serves expert_neighbours="all"
        self.expert = (DemoExpert.from_demonstrations(demos, k=k)
                       if expert_neighbours == "all" else None)
        self.demos = demos
        mean, std = demos.obs_stats()
        self.demo_sampler = DemoBatchSampler(demos, mean, std, n_sampled_goal, device=device)
        kwargs: dict[str, Any] = {
            "net_arch": list(net_arch),
            "n_critics": 1,
            "features_extractor_class": NormalizedGoalExtractor,
            "features_extractor_kwargs": {"mean": mean.tolist(), "std": std.tolist()},
            "optimizer_kwargs": _fused_adam_kwargs(device),
        }
        kwargs.update(policy_kwargs or {})
        super().__init__(
            "MultiInputPolicy",
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=None,
            replay_buffer_class=DEXReplayBuffer,
            replay_buffer_kwargs={"n_sampled_goal": n_sampled_goal,
                                  "goal_selection_strategy": "future"},
            # DDPG: no delayed updates, no target smoothing (noise clipped to zero).
            policy_delay=1,
            target_policy_noise=0.1,
            target_noise_clip=0.0,
            policy_kwargs=kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=True,
        )
        if not isinstance(self.observation_space, spaces.Dict):
            raise ValueError("DEX needs a goal-dict env (observation, achieved/desired goal)")
        m = self.action_space.shape[0]
        demo_dim = demos.episodes[0].actions.shape[1]
        if demo_dim != m:
            raise ValueError(
                f"demonstration actions have {demo_dim} entries, the env "
                f"{m}: are they from another task?"
            )
        # (SB3 vectorises it over several envs when learning starts)
        self.action_noise = NormalActionNoise(np.zeros(m), action_noise_std * np.ones(m))
        self.last_critic_loss = float("nan")
        self.last_actor_loss = float("nan")
        if prefill_demos:
            prefill_her_buffer(self.replay_buffer, demos, self.env)

    def _sample_action(self, learning_starts: int, action_noise: Any = None,
                       n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """SB3's exploration action (policy output plus noise, clipped), with the actor called
        directly on the normalised ``[observation, desired_goal]`` instead of through
        ``predict`` and its per-call preprocessing (the same numbers)."""
        extractor = self.actor.features_extractor
        if (self.num_timesteps < learning_starts or self._last_obs is None
                or not isinstance(extractor, NormalizedGoalExtractor)):
            return super()._sample_action(learning_starts, action_noise, n_envs)
        obs = self._last_obs
        x = np.concatenate([np.asarray(obs[k]).reshape(n_envs, -1) for k in OBS_KEYS], axis=1)
        with torch.no_grad():
            scaled = self.actor.mu(extractor.norm(
                torch.as_tensor(x, dtype=torch.float32, device=self.device))).cpu().numpy()
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled), scaled

    @staticmethod
    def _states(obs: dict[str, torch.Tensor]) -> np.ndarray:
        return np.concatenate([obs[k].cpu().numpy().reshape(obs[k].shape[0], -1)
                               for k in OBS_KEYS], axis=1)

    def _expert_all(self, data: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``pi_e`` over every demonstration state at the minibatch's states and next states:
        one neighbour search for both, skipping the real rows whose actions the buffer has
        cached (:class:`DEXReplayBuffer`)."""
        assert self.expert is not None
        s, s_next = self._states(data.observations), self._states(data.next_observations)
        b = s.shape[0]
        buf = self.replay_buffer
        real = buf.last_real if isinstance(buf, DEXReplayBuffer) else None
        if real is None or self._vec_normalize_env is not None:
            out = self.expert(np.concatenate([s, s_next]))
        else:
            buf.last_real = None
            bi, ei = real
            n_real = bi.shape[0]
            if buf.expert_cache is None:
                buf.expert_cache = np.empty(
                    (buf.buffer_size, buf.n_envs, 2, self.action_space.shape[0]))
            hit = np.zeros(b, dtype=bool)
            hit[:n_real] = buf.expert_cached[bi, ei]
            need = np.flatnonzero(~hit)
            out = np.empty((2 * b, buf.expert_cache.shape[-1]))
            if need.size:
                fresh = self.expert(np.concatenate([s[need], s_next[need]]))
                out[need], out[b + need] = fresh[: need.size], fresh[need.size:]
                miss = need[need < n_real]  # real rows computed now: cache them
                buf.expert_cache[bi[miss], ei[miss], 0] = fresh[: miss.size]
                buf.expert_cache[bi[miss], ei[miss], 1] = fresh[need.size: need.size + miss.size]
                buf.expert_cached[bi[miss], ei[miss]] = True
            got = np.flatnonzero(hit)
            if got.size:
                cached = buf.expert_cache[bi[got], ei[got]]
                out[got], out[b + got] = cached[:, 0], cached[:, 1]
        actions = torch.as_tensor(out, dtype=torch.float32, device=self.device)
        return actions[:b], actions[b:]

    def _expert_pair(self, data: Any, f: torch.Tensor, f_next: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """``pi_e`` at the minibatch's states and next states."""
        if self.expert_neighbours == "all":
            return self._expert_all(data)
        z, a, z_next, a_next = self.demo_sampler.sample(f.shape[0])
        out = knn_regression(torch.stack((f, f_next)), torch.stack((z, z_next)),
                             torch.stack((a, a_next)), self.k)
        return out[0], out[1]

    def collect_rollouts(self, env: Any, callback: Any, train_freq: TrainFreq,
                         replay_buffer: Any, action_noise: Any = None,
                         learning_starts: int = 0, log_interval: int | None = None) -> Any:
        """SB3's rollout; under the episode schedule the round is cut at the ``learn`` budget,
        so that a budget that is not a whole number of episodes is not overshot."""
        if self._rounds and train_freq.unit == TrainFrequencyUnit.STEP:
            left = max(1, math.ceil((self._total_timesteps - self.num_timesteps) / env.num_envs))
            train_freq = TrainFreq(min(int(train_freq.frequency), left), train_freq.unit)
        return super().collect_rollouts(env, callback, train_freq, replay_buffer, action_noise,
                                        learning_starts, log_interval)

    def train(self, gradient_steps: int, batch_size: int = 128) -> None:
        """DDPG updates with the expert-distance term in the target and the actor loss.

        Under the episode schedule ``gradient_steps`` is the number of transitions just
        collected; it runs ``updates_per_episode / episode_steps`` updates per transition
        (fractions carried over to the next round).

        The (fixed, non-learnt) normalised features of each minibatch are computed once and fed
        to the actor, the critic and their targets, and to the expert's neighbour search; the
        actor loss back-propagates into the actor's parameters only.
        """
        if self._rounds:
            due = self._update_carry + gradient_steps * self._updates_per_transition
            gradient_steps = int(due + 1e-9)
            self._update_carry = due - gradient_steps
        if gradient_steps <= 0:
            return
        self.policy.set_training_mode(True)
        actor, critic = self.actor, self.critic
        self._update_learning_rate([actor.optimizer, critic.optimizer])
        extract = actor.features_extractor
        mu, mu_target = actor.mu, self.actor_target.mu
        q_nets, q_targets = critic.q_networks, self.critic_target.q_networks
        actor_params = list(actor.parameters())
        aux, gamma = self.aux_weight, self.gamma
        dim = float(self.action_space.shape[0])
        critic_losses, actor_losses, distances = [], [], []
        sources = [*critic.parameters(), *actor_params]
        targets = [*self.critic_target.parameters(), *self.actor_target.parameters()]
        if len(sources) != len(targets):
            raise RuntimeError("actor/critic and their targets have different parameters")
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            with torch.no_grad():
                f = extract(data.observations)
                f_next = extract(data.next_observations)
                expert, expert_next = self._expert_pair(data, f, f_next)
                next_actions = mu_target(f_next).clamp(-1, 1)
                next_in = torch.cat([f_next, next_actions], dim=1)
                next_q = torch.cat([q(next_in) for q in q_targets], dim=1).min(
                    dim=1, keepdim=True).values
                aux_next = -((next_actions - expert_next) ** 2).sum(1, keepdim=True) / dim
                target = (data.rewards + (1 - data.dones) * gamma * (next_q + aux * aux_next)
                          ).clamp(max=0.0)  # rewards and the distance term are <= 0
            q_in = torch.cat([f, data.actions], dim=1)
            critic_loss = sum(F.mse_loss(q(q_in), target) for q in q_nets)
            assert isinstance(critic_loss, torch.Tensor)
            critic.optimizer.zero_grad(set_to_none=True)
            critic_loss.backward()
            critic.optimizer.step()

            pi = mu(f)
            distance = ((pi - expert) ** 2).sum(1) / dim
            q_pi = q_nets[0](torch.cat([f, pi], dim=1)).squeeze(1)
            actor_loss = (-q_pi + aux * distance).mean()
            actor.optimizer.zero_grad(set_to_none=True)
            actor_loss.backward(inputs=actor_params)
            actor.optimizer.step()
            critic_losses.append(critic_loss.detach())
            actor_losses.append(actor_loss.detach())
            distances.append(distance.detach().mean())

            # SB3's polyak_update as two foreach calls over all the tensors (the same
            # elementwise operations, so the same numbers, without a Python loop per tensor)
            with torch.no_grad():
                torch._foreach_mul_(targets, 1.0 - self.tau)
                torch._foreach_add_(targets, sources, alpha=self.tau)
            polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
            polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        if not critic_losses:
            return
        self.last_critic_loss = float(torch.stack(critic_losses).mean())
        self.last_actor_loss = float(torch.stack(actor_losses).mean())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/actor_loss", self.last_actor_loss)
        self.logger.record("train/critic_loss", self.last_critic_loss)
        self.logger.record("train/expert_distance", float(torch.stack(distances).mean()))

    def _excluded_save_params(self) -> list[str]:
        # The expert (a KD-tree), the demonstration sampler and the demonstrations are rebuilt
        # from data, never pickled.
        return [*super()._excluded_save_params(), "expert", "demo_sampler", "demos"]
