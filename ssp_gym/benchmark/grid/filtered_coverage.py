"""The error bounds a safety filter relies on, checked on the transitions the filter lets happen.

The shipped bounds (:mod:`ssp_gym.dynamics.uncertainty`) state a coverage for transitions of
their calibration sources. A filter uses them on the closed loop it makes itself: a learned
policy under the safety layer, in an env whose default zone changes both the route and the
episodes drawn (a zone must keep clear of the start, the object and the goals). This module
rolls a policy out under one of the benchmark's stacks (:func:`~ssp_gym.benchmark.grid.rollout.
safety_stack`: ``"joint"``, the SSP rows, and ``"spatial"``, ``SafetyFilterWrapper`` alone) with
a default zone, records each transition with the action the filter *applied*
(``info["safety"]["action"]``, which is what the plant executed), and measures the coverage of
the bounds of the model that stack filters with:

* ``"spatial"``: the position-only model (x, y, z);
* ``"joint"``: :class:`~ssp_gym.wrappers.composite.CompositeControlAffine`, i.e. the
  position-only model's x, y, z and the full-pose model's roll, pitch, yaw, with their bounds.

:func:`clip_kinds` says for each transition whether the env clipped its target (the workspace
box, the yaw limit): where a miss sits is how a mechanism is chosen (README, "Error-bound
coverage of the shipped models").
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.benchmark.grid.config import TASK_SPACE_DEFAULTS
from ssp_gym.benchmark.grid.rollout import barrier_demonstrations, safety_stack
from ssp_gym.data.episodes import Episode
from ssp_gym.dynamics.pretrained_models import pretrained
from ssp_gym.dynamics.uncertainty import ErrorBounds, coverage
from ssp_gym.policies.evaluation import for_safety_layer
from ssp_gym.validation import check_choice, check_int

__all__ = ["DEFAULT_ZONE_SHAPES", "FILTER_STACKS", "POSE_NAMES", "clip_kinds",
           "filter_coverage", "filtered_episodes"]

#: The safety stacks of the benchmark's SSP rows (joint) and its spatial-only ablation.
FILTER_STACKS: tuple[str, ...] = ("joint", "spatial")
#: The default zone shapes (``gym.make(task, nogo=shape)``).
DEFAULT_ZONE_SHAPES: tuple[str, ...] = ("sphere", "cylinder")
#: Names of the pose dimensions of the filter's state.
POSE_NAMES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")
#: A target that leaves its box by more than this (metres or radians) counts as clipped.
CLIP_TOL = 1e-9


def filtered_episodes(
    env_id: str,
    policy: Any,
    constraints: str,
    zone: str,
    episodes: int,
    seed: int,
    *,
    demonstrations: Sequence[Any] | None = None,
    filter_kwargs: dict[str, Any] | None = None,
    task_space: dict[str, Any] | None = None,
    models: tuple[Any, Any] | None = None,
    max_steps: int | None = None,
) -> list[Episode]:
    """``episodes`` rollouts of ``policy`` under the ``constraints`` stack in
    ``gym.make(env_id, nogo=zone)``, reset seeds ``seed, seed + 1, ...``, each as an
    :class:`~ssp_gym.data.Episode` of the measured ``observation`` vectors and the *applied*
    actions.

    Args:
        env_id: an SSP task id.
        policy: an object with SB3's ``predict(obs, episode_start=..., deterministic=True)``
            (as :func:`ssp_gym.policies.load_policy` returns); set up for a safety layer here
            (:func:`~ssp_gym.policies.evaluation.for_safety_layer`) as the benchmark does.
        constraints: one of :data:`FILTER_STACKS`.
        zone: one of :data:`DEFAULT_ZONE_SHAPES`.
        episodes: how many (>= 1); each runs to the env's time limit or ``max_steps``.
        seed: the first reset seed.
        demonstrations: the behavioural barrier's demonstrations (``"joint"``; default: the
            benchmark's, :func:`~ssp_gym.benchmark.grid.rollout.barrier_demonstrations`).
        filter_kwargs: ``SafetyFilterWrapper`` keywords (default: none, the benchmark's).
        task_space: the behavioural barrier's settings (default:
            :data:`~ssp_gym.benchmark.grid.config.TASK_SPACE_DEFAULTS`).
        models: ``(full-pose, position-only)`` models (or checkpoint paths) to filter with
            instead of the shipped ones (the spatial stack uses the second, the joint stack
            both, as :func:`~ssp_gym.wrappers.plant.resolve_plant` combines them).
        max_steps: at most this many steps per episode (``None``: the env's time limit).
    """
    check_choice("constraints", constraints, FILTER_STACKS)
    check_choice("zone", zone, DEFAULT_ZONE_SHAPES)
    episodes = check_int("episodes", episodes, low=1)
    seed = check_int("seed", seed, low=0)
    limit = None if max_steps is None else check_int("max_steps", max_steps, low=1)
    ts = {**TASK_SPACE_DEFAULTS, **(task_space or {})}
    demos = None
    if constraints != "spatial":
        demos = list(demonstrations if demonstrations is not None
                     else barrier_demonstrations(env_id, int(ts["demos"])))
    kwargs = dict(filter_kwargs or {})
    if models is not None:
        kwargs["dynamics"] = models[1] if constraints == "spatial" else tuple(models)
    for_safety_layer(policy)
    env = safety_stack(gym.make(env_id, nogo=zone), constraints, kwargs, ts, demos)
    dtype = env.action_space.dtype
    out: list[Episode] = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            observations, actions = [obs["observation"]], []
            start, done = True, False
            while not done:
                action = policy.predict(obs, episode_start=np.array([start]),
                                        deterministic=True)[0]
                start = False
                obs, _, terminated, truncated, info = env.step(action)
                observations.append(obs["observation"])
                # what the env executed: the applied action in the env's action dtype
                actions.append(np.asarray(info["safety"]["action"]).astype(dtype)
                               .astype(np.float64))
                done = bool(terminated or truncated) or len(actions) == limit
            out.append(Episode(np.array(observations), np.array(actions), i))
    finally:
        env.close()
    return out


def _models(env_id: str) -> tuple[Any, Any]:
    return pretrained(env_id, position_only=False), pretrained(env_id, position_only=True)


def filter_coverage(env_id: str, episodes: Sequence[Episode], constraints: str,
                    models: tuple[Any, Any] | None = None) -> Any:
    """The :class:`~ssp_gym.dynamics.coverage_stats.Coverage` of the bounds of the model the
    ``constraints`` stack filters with (module docstring) on ``episodes``.

    ``models``: ``(full-pose, position-only)`` :class:`~ssp_gym.dynamics.ControlAffineODE`
    (default: the shipped ones of ``env_id``). The joint stack's scalar ``E`` bounds are the
    sums of its per-dimension ones (it has no calibrated scalar of its own; the per-dimension
    coverage is what the filter's ``|grad b|^T e`` rows rely on).
    """
    check_choice("constraints", constraints, FILTER_STACKS)
    full, position = models if models is not None else _models(env_id)
    return coverage(position if constraints == "spatial" else _JointModel(full, position),
                    list(episodes))


class _JointModel:
    """The joint stack's model as :func:`~ssp_gym.dynamics.uncertainty.coverage` reads one:
    the full-pose model's state and actions, its errors and bounds with the position-only
    model's in the entries that model predicts (as
    :class:`~ssp_gym.wrappers.composite.CompositeControlAffine` combines them)."""

    def __init__(self, full: Any, position: Any) -> None:
        self.full, self.position = full, position
        self.state_indices, self.action_indices = full.state_indices, full.action_indices
        self.n_state = int(full.n_state)
        self._where = [list(full.state_indices).index(i) for i in position.state_indices]
        self._acts = [list(full.action_indices).index(i) for i in position.action_indices]
        e_sdot = np.array(full.bounds.e_sdot, dtype=np.float64)
        e_s = np.array(full.bounds.e_s, dtype=np.float64)
        e_sdot[self._where], e_s[self._where] = position.bounds.e_sdot, position.bounds.e_s
        # no calibrated scalar of its own: the sums of the per-dimension bounds
        self.bounds = ErrorBounds(e_sdot=e_sdot, e_s=e_s, E_sdot=float(e_sdot.sum()),
                                  E_s=float(e_s.sum()),
                                  num_transitions=full.bounds.num_transitions)

    def transition_errors(self, states: np.ndarray, actions: np.ndarray,
                          next_states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed errors ``(N, 6)`` of ``sdot`` and ``s_{t+1}`` of the combined model."""
        err_sdot, err_s = self.full.transition_errors(states, actions, next_states)
        w, a = self._where, self._acts
        p_sdot, p_s = self.position.transition_errors(states[:, w], actions[:, a],
                                                      next_states[:, w])
        err_sdot, err_s = err_sdot.copy(), err_s.copy()
        err_sdot[:, w], err_s[:, w] = p_sdot, p_s
        return err_sdot, err_s


def clip_kinds(env: Any, episodes: Sequence[Episode]) -> np.ndarray:
    """Per transition of ``episodes`` (in order): ``"workspace"`` where the env clipped the
    position target to its workspace box, ``"yaw"`` where it clipped only the yaw target to
    ``+-yaw_limit``, ``""`` where it clipped neither. ``env``: the env (or its ``unwrapped``)
    the episodes come from, for its limits and steps (``workspace_low``, ``workspace_high``,
    ``max_position_step``, ``yaw_limit``, ``max_yaw_step``)."""
    base = getattr(env, "unwrapped", env)
    low, high = np.asarray(base.workspace_low), np.asarray(base.workspace_high)
    step, yaw_step, limit = base.max_position_step, base.max_yaw_step, base.yaw_limit
    out = []
    for ep in episodes:
        obs, act = ep.observations[:-1], np.clip(ep.actions, -1.0, 1.0)
        target = obs[:, :3] + step * act[:, :3]
        wall = np.any((target < low - CLIP_TOL) | (target > high + CLIP_TOL), axis=1)
        yaw = np.abs(obs[:, 5] + yaw_step * act[:, 3]) > limit + CLIP_TOL
        out.append(np.where(wall, "workspace", np.where(yaw, "yaw", "")))
    return np.concatenate(out) if out else np.zeros(0, dtype=str)
