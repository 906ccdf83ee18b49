"""DEX's replay: the HER buffer that keeps each stored row's expert action
(:class:`DEXReplayBuffer`), its prefill with the demonstrations (:func:`prefill_her_buffer`),
and the mixin that stores the action a safety filter applied instead of the agent's nominal one
(:class:`AppliedActionMixin`); see :mod:`ssp_gym.policies.dex`."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.her import HerReplayBuffer

from ssp_gym.policies.demos import Demonstrations
from ssp_gym.wrappers.sb3 import DEFAULT_STORE, STORE_MODES, to_policy_scale

__all__ = ["AppliedActionMixin", "DEXReplayBuffer", "prefill_her_buffer"]


class AppliedActionMixin:
    """Choose which action an off-policy algorithm's buffer keeps when it learns under a
    :class:`~ssp_gym.wrappers.SafetyFilterWrapper`: the agent's nominal one or the one the
    filter applied (``info["safety"]["action"]``). Without a filter nothing changes. Mix in
    before the SB3 off-policy class. With ``"applied"`` it is the algorithm-level counterpart
    of :class:`ssp_gym.wrappers.SafeHerReplayBuffer` (same conversion,
    :func:`ssp_gym.wrappers.sb3.to_policy_scale`), for algorithms such as :class:`DEX` that
    manage their own buffer.

    :attr:`store_action` (set with :meth:`set_store_action`):

    - ``"nominal"`` (default, :data:`ssp_gym.wrappers.sb3.DEFAULT_STORE`, as for SB3's
      buffers there): the filter is part of the environment the agent learns. The
      transition ``(s, a_nominal, s')`` is Markov (the filter is a function of the state and the
      nominal), and the critic is fitted on exactly the actions the actor proposes.
    - ``"applied"``: each replayed transition is one the plant's dynamics produced from the
      stored action, so the critic learns ``Q(s, a_applied)``. Near a wall or a zone the filter
      maps a whole region of nominal actions onto a few applied ones, so the critic never sees
      the nominal actions the actor proposes there and extrapolates to them. An actor that
      maximises that extrapolation can settle on pushing into a wall: SAC+HER trained 20k steps
      under the filter on NeedleReach with its cylinder reached the goal in 0.00 of 20 held-out
      episodes with ``"applied"`` (it pressed into a workspace corner) and 0.95 with
      ``"nominal"`` (bare: 1.00, colliding); DEX reached 1.00 with either (docs/performance.md).
    """

    #: ``"nominal"`` or ``"applied"`` (class docstring); set it with :meth:`set_store_action`.
    store_action: str = DEFAULT_STORE

    def set_store_action(self, store: str) -> None:
        """Choose which action the buffer keeps under a filter (class docstring)."""
        if store not in STORE_MODES:
            raise ValueError(f"store_action must be one of {STORE_MODES}, got {store!r}")
        self.store_action = store

    def _store_transition(self, replay_buffer: Any, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
                          ) -> None:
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


