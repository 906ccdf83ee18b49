"""What a safety filter reports: the ``info["safety"]`` schema and the episode statistics.

Both filters (:class:`~ssp_gym.wrappers.SafetyFilterWrapper` per env and
:class:`~ssp_gym.wrappers.VectorSafetyFilter` over a vector env) write the same keys
(:data:`SAFETY_INFO_KEYS`, documented in :class:`SafetyInfo`); the vector filter's values are
arrays over its sub-envs (with the ``_safety`` mask of vector infos).
"""

from __future__ import annotations

import math
from typing import Any, TypedDict

import numpy as np

__all__ = ["EpisodeSafetyStats", "SafetyInfo", "SAFETY_INFO_KEYS", "STATUSES", "stack_episodes",
           "stack_infos"]

#: The values of ``info["safety"]["status"]``.
STATUSES = ("ok", "relaxed", "fallback", "violated", "autoreset")


class SafetyInfo(TypedDict, total=False):
    """``info["safety"]`` of one filtered step (per sub-env arrays in the vector filter).

    * ``nominal_action``, ``action``: what the agent asked for (clipped to the action box) and
      what the env applied (full env action vectors).
    * ``intervened``: whether the two differ.
    * ``status``: ``"ok"`` (the hard QP was solved), ``"relaxed"`` (behavioural rows relaxed),
      ``"fallback"`` (braking: the spatial rows could not be met, or an invalid action or an
      unsafe start was braked), ``"violated"`` (after the step the measured state is inside a
      zone or its guard band -- some spatial barrier is negative -- or the env reported a
      collision; whatever the QP did), and in the vector filter ``"autoreset"`` (the vector env
      reset that sub-env instead of stepping it). A colliding step never reads ``"ok"``.
    * ``qp_status``: ``"closed_form"`` (no solver call was needed), proxsuite's status of the
      last QP solved, or ``"not_solved"``; ``method``: ``"closed_form"`` or ``"proxsuite"``.
    * ``fallback``: ``None``, ``"max_margin"``, ``"zero"``, ``"invalid_action"`` or
      ``"unsafe_start"``.
    * ``barrier_values``: every row's ``b(s)`` at the state the QP used (spatial rows first);
      ``min_spatial_barrier``: their minimum over the spatial rows; ``next_min_spatial_barrier``:
      the same at the measured state after the step (what ``"violated"`` tests).
    * ``active``: which rows are tight; ``slack``: the behavioural rows' slacks;
      ``max_violation``: the worst normalised spatial residual (``<= ~0`` unless braking).
    * ``deadlock_escape``: whether the nominal was steered around a zone.
    * ``e_sdot``, ``e_s``: the error bounds the robust rows used this step;
      ``bounds_inflated``: whether they are above the model's calibrated ones; ``gain_max``:
      the largest actuator gain the rows tolerated (``1.0``: the model's; above it after the
      bound adaptation read a residual as a gain, :mod:`ssp_gym.wrappers.adapt`).
    * ``solve_time`` (seconds; only with ``record_timing=True``, since wall-clock time would make
      the info non-deterministic for ``gymnasium.utils.env_checker.check_env``).
    * ``identification`` (``None`` where identification is off; per sub-env in the vector
      filter): the plant
      identification of :mod:`ssp_gym.wrappers.online` -- ``running`` (the identifiers have
      started: some residual left the calibrated bounds, or a mismatch / noise / delay was
      declared), ``corrected`` (the QP uses the corrected model or the observer), ``delay``
      (steps, the one the QP uses), ``delay_estimate`` and ``delay_evidence`` (the
      log-likelihood-ratio statistic by which it beats the best other lag), per action axis
      ``gain``, ``gain_std``, ``gain_identified``, ``gain_differs``, ``excited_steps``,
      ``lag_pole``, ``lag_pole_std``, ``lag_time_constant`` (seconds, ``0``: no lag),
      ``gain_max`` (the correction's gain tolerance), ``observer`` (whether the Kalman observer
      gives the QP its state), ``noise_std`` (the noise level, metres per state dimension),
      ``observer_estimate`` and ``observer_e_s`` (its state estimate after the step and the
      radius its error lies in at level 0.995 per dimension; ``None`` when off).
    """

    nominal_action: np.ndarray
    action: np.ndarray
    intervened: Any
    status: Any
    fallback: Any
    qp_status: Any
    method: Any
    barrier_values: np.ndarray
    min_spatial_barrier: Any
    next_min_spatial_barrier: Any
    active: np.ndarray
    slack: np.ndarray
    max_violation: Any
    deadlock_escape: Any
    e_sdot: np.ndarray | None
    e_s: np.ndarray | None
    bounds_inflated: Any
    gain_max: Any
    solve_time: Any
    identification: Any


#: Every key of ``info["safety"]`` but the optional ``solve_time``.
SAFETY_INFO_KEYS: tuple[str, ...] = tuple(
    k for k in SafetyInfo.__annotations__ if k != "solve_time"
)


class EpisodeSafetyStats:
    """Running per-episode statistics of a safety filter (reset with :meth:`reset`).

    ``as_dict()`` is what ``info["safety_episode"]`` holds at the end of an episode.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Start a new episode."""
        self.steps = 0
        self.interventions = 0
        self.correction_sum = 0.0
        self.correction_max = 0.0
        self.min_barrier = math.inf
        self.collisions = 0
        self.fallbacks = 0
        self.relaxations = 0
        self.violations = 0
        self.solve_time_sum = 0.0

    def update(self, correction: float, intervened: bool, min_barrier: float,
               collision: bool, status: str, solve_time: float = 0.0) -> None:
        """Count one step (``min_barrier``: the smallest spatial barrier value it saw)."""
        self.steps += 1
        self.interventions += int(intervened)
        self.correction_sum += correction
        self.correction_max = max(self.correction_max, correction)
        if not math.isnan(min_barrier):
            self.min_barrier = min(self.min_barrier, min_barrier)
        self.collisions += int(collision)
        self.fallbacks += int(status == "fallback")
        self.relaxations += int(status == "relaxed")
        self.violations += int(status == "violated")
        self.solve_time_sum += solve_time

    def as_dict(self) -> dict[str, float | int]:
        """The episode's statistics as plain numbers."""
        steps = max(self.steps, 1)
        return {
            "steps": self.steps,
            "interventions": self.interventions,
            "intervention_rate": self.interventions / steps,
            "mean_correction": self.correction_sum / steps,
            "max_correction": self.correction_max,
            "min_barrier": self.min_barrier,
            "collisions": self.collisions,
            "relaxations": self.relaxations,
            "fallbacks": self.fallbacks,
            "violations": self.violations,
            "mean_solve_time": self.solve_time_sum / steps,
        }


def stack_infos(infos: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-system ``info["safety"]`` dicts (same keys, same shapes) as one dict of arrays over
    the systems, as a vector filter reports them: arrays stacked, numbers and booleans as
    numeric arrays, strings and ``None`` as object arrays; an array entry that is ``None`` for
    some systems (no bound known) is ``nan`` there, ``None`` where it is for all."""
    out: dict[str, Any] = {}
    for key, first in infos[0].items():
        values = [d[key] for d in infos]
        kind = type(first)
        if kind is np.ndarray and all(type(v) is np.ndarray for v in values):
            out[key] = np.stack(values)
        elif kind is bool or kind is float or kind is int or kind is np.float64:
            out[key] = np.array(values)
        else:
            out[key] = _stack_mixed(key, values)
    return out


def _stack_mixed(key: str, values: list[Any]) -> Any:
    """:func:`stack_infos` for entries that are not all arrays or all numbers."""
    arrays = [v for v in values if isinstance(v, np.ndarray)]
    if arrays:
        fill = np.full(arrays[0].shape, np.nan)
        return np.stack([fill if v is None else v for v in values])
    if all(v is None for v in values) and key in ("e_sdot", "e_s"):
        return None
    if any(v is None or isinstance(v, str) for v in values):
        return np.array(values, dtype=object)
    return np.array(values)


def stack_episodes(episodes: dict[int, dict[str, float | int]], n: int
                   ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The statistics of the episodes that ended (``{system: stats}``) as vector-info arrays
    over ``n`` systems (0 where none ended) and their mask."""
    keys = next(iter(episodes.values())).keys()
    stacked = {k: np.array([episodes[i][k] if i in episodes else 0 for i in range(n)])
               for k in keys}
    return stacked, np.isin(np.arange(n), list(episodes))
