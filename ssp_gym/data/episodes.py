"""Demonstration episodes as plain numpy arrays (no gymnasium, no minari).

An :class:`Episode` keeps the *whole* flat observation vector and the whole action of every
step, so one dataset serves every model: a :class:`~ssp_gym.dynamics.ControlAffineODE` picks its
own state and action entries. :class:`Transitions` is the flat ``(s_t, a_t, s_{t+1})`` view used
for uncertainty quantification, :func:`make_segments` the multi-step view used for training.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ssp_gym.validation import check_index_list

__all__ = [
    "Episode",
    "Transitions",
    "episodes_to_transitions",
    "make_segments",
    "validate_episodes",
]


@dataclass(frozen=True)
class Episode:
    """One demonstration: ``T + 1`` observations and the ``T`` actions between them.

    Attributes:
        observations: ``(T + 1, d_obs)`` float64, the flat observation vector (for goal-dict
            environments the ``"observation"`` entry) from the reset to the last step.
        actions: ``(T, d_act)`` float64, ``actions[t]`` was applied in ``observations[t]``.
        episode_id: the episode's index in its dataset.
        desired_goals: ``(T + 1, g)`` float64, the ``"desired_goal"`` entry of every
            observation of a goal-dict environment (``None``: not recorded). What a task's
            behaviour frame reads besides the observation
            (:meth:`ssp_gym.envs.psm_env.PSMEnv.behaviour_frame`).
    """

    observations: np.ndarray
    actions: np.ndarray
    episode_id: int = 0
    desired_goals: np.ndarray | None = None

    def __post_init__(self) -> None:
        obs = np.asarray(self.observations, dtype=np.float64)
        act = np.asarray(self.actions, dtype=np.float64)
        if obs.ndim != 2 or act.ndim != 2:
            raise ValueError(
                f"episode {self.episode_id}: observations must be (T+1, d_obs) and actions "
                f"(T, d_act); got shapes {obs.shape} and {act.shape}"
            )
        if obs.shape[0] != act.shape[0] + 1:
            raise ValueError(
                f"episode {self.episode_id}: need exactly one more observation than actions;"
                f" got {obs.shape[0]} observations and {act.shape[0]} actions"
            )
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(act))):
            raise ValueError(
                f"episode {self.episode_id}: observations or actions contain NaN or inf;"
                " drop or repair that episode before training"
            )
        object.__setattr__(self, "observations", obs)
        object.__setattr__(self, "actions", act)
        if self.desired_goals is not None:
            goals = np.asarray(self.desired_goals, dtype=np.float64)
            if goals.ndim == 1:
                goals = goals[:, None]
            if goals.ndim != 2 or goals.shape[0] != obs.shape[0]:
                raise ValueError(
                    f"episode {self.episode_id}: desired_goals must be (T+1, g) with one row "
                    f"per observation ({obs.shape[0]}), got shape {goals.shape}"
                )
            if not np.all(np.isfinite(goals)):
                raise ValueError(f"episode {self.episode_id}: desired_goals contain NaN or inf")
            object.__setattr__(self, "desired_goals", goals)

    def goal_observations(self) -> dict[str, np.ndarray]:
        """The episode's observations as a batched goal dict (``observation`` ``(T + 1, d)``,
        ``desired_goal`` ``(T + 1, g)``), as a goal env's ``behaviour_frame`` reads them.

        Raises:
            ValueError: the episode has no ``desired_goals``.
        """
        if self.desired_goals is None:
            raise ValueError(
                f"episode {self.episode_id} has no desired_goals: load it with "
                "ssp_gym.data.load_episodes from a Minari dataset of a goal env (which keeps "
                "them) or build it with Episode(..., desired_goals=...)"
            )
        return {"observation": self.observations, "desired_goal": self.desired_goals}

    @property
    def num_steps(self) -> int:
        """Number of transitions ``T``."""
        return int(self.actions.shape[0])


@dataclass(frozen=True)
class Transitions:
    """Flat transitions ``(s_t, a_t, s_{t+1})`` of several episodes.

    Attributes:
        states: ``(N, n)`` the selected state entries at ``t``.
        actions: ``(N, m)`` the selected action entries applied at ``t``.
        next_states: ``(N, n)`` the selected state entries at ``t + 1``.
        episode_ids: ``(N,)`` int64, which episode each transition comes from.
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    episode_ids: np.ndarray

    def __len__(self) -> int:
        return int(self.states.shape[0])


def validate_episodes(episodes: Sequence[Episode]) -> tuple[int, int]:
    """Check that ``episodes`` is non-empty and consistent; return ``(d_obs, d_act)``."""
    if len(episodes) == 0:
        raise ValueError("the dataset holds no episodes: collect demonstrations first")
    d_obs = episodes[0].observations.shape[1]
    d_act = episodes[0].actions.shape[1]
    for ep in episodes:
        if ep.observations.shape[1] != d_obs or ep.actions.shape[1] != d_act:
            raise ValueError(
                f"episode {ep.episode_id} has observation/action width "
                f"{ep.observations.shape[1]}/{ep.actions.shape[1]}, expected {d_obs}/{d_act}"
            )
    if sum(ep.num_steps for ep in episodes) == 0:
        raise ValueError("the dataset's episodes contain no transitions")
    return d_obs, d_act


def _check_indices(indices: Sequence[int] | None, width: int, what: str) -> np.ndarray:
    if indices is None:
        return np.arange(width)
    # integers only: an index 2.9 is refused, not truncated to 2
    idx = check_index_list(f"{what} indices", indices, unique=False)
    if idx.ndim != 1 or idx.size == 0:
        raise ValueError(f"{what} indices must be a non-empty 1-D sequence, got {indices!r}")
    if idx.min() < 0 or idx.max() >= width:
        raise ValueError(f"{what} indices {list(idx)} do not fit a {what} vector of width {width}")
    return idx


def episodes_to_transitions(
    episodes: Sequence[Episode],
    state_indices: Sequence[int] | None = None,
    action_indices: Sequence[int] | None = None,
) -> Transitions:
    """Flatten ``episodes`` into :class:`Transitions` of the selected entries (all if ``None``)."""
    d_obs, d_act = validate_episodes(episodes)
    si = _check_indices(state_indices, d_obs, "observation")
    ai = _check_indices(action_indices, d_act, "action")
    states, actions, nexts, ids = [], [], [], []
    for ep in episodes:
        states.append(ep.observations[:-1, si])
        nexts.append(ep.observations[1:, si])
        actions.append(ep.actions[:, ai])
        ids.append(np.full(ep.num_steps, ep.episode_id, dtype=np.int64))
    return Transitions(
        states=np.concatenate(states),
        actions=np.concatenate(actions),
        next_states=np.concatenate(nexts),
        episode_ids=np.concatenate(ids),
    )


def make_segments(
    episodes: Sequence[Episode],
    horizon: int,
    state_indices: Sequence[int] | None = None,
    action_indices: Sequence[int] | None = None,
    offsets: Sequence[int] | int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Cut episodes into disjoint segments of ``horizon`` steps.

    Segment ``k`` of an episode starts at ``offset + k * horizon``; only complete segments are
    kept. Disjoint segments mean one pass over all segments visits every transition (after the
    offset) exactly once, which is what :func:`~ssp_gym.dynamics.train_dynamics` calls an epoch.

    Args:
        episodes: the demonstrations.
        horizon: steps per segment ``h``.
        state_indices, action_indices: the entries to keep (all if ``None``).
        offsets: the first start step, one per episode or one for all (``0 <= offset < horizon``).

    Returns:
        ``states`` of shape ``(S, h + 1, n)`` and ``actions`` of shape ``(S, h, m)``.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    d_obs, d_act = validate_episodes(episodes)
    si = _check_indices(state_indices, d_obs, "observation")
    ai = _check_indices(action_indices, d_act, "action")
    offs = np.broadcast_to(np.asarray(offsets, dtype=np.int64), (len(episodes),))
    seg_s, seg_a = [], []
    for ep, off in zip(episodes, offs, strict=True):
        n_seg = (ep.num_steps - int(off)) // horizon
        if n_seg <= 0:
            continue
        starts = int(off) + horizon * np.arange(n_seg)
        t_s = starts[:, None] + np.arange(horizon + 1)[None, :]
        t_a = starts[:, None] + np.arange(horizon)[None, :]
        seg_s.append(ep.observations[t_s][:, :, si])
        seg_a.append(ep.actions[t_a][:, :, ai])
    if not seg_s:
        raise ValueError(
            f"no episode is long enough for segments of horizon {horizon}: "
            f"use a shorter --horizon or longer episodes"
        )
    return np.concatenate(seg_s), np.concatenate(seg_a)
