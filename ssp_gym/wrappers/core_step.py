"""The filter core's step pieces as functions: the filter, the action checks, the bounds, the
info. :class:`~ssp_gym.wrappers.core.FilterCore` calls them for one system or for each system
of a batch, so each is written once.

* :func:`build_safety_filter`: the :class:`~ssp_gym.safety.SafetyFilter` over a layer's rows.
* :func:`check_action`, :func:`check_actions`: one action or a batch, checked
  (``invalid_action``).
* :func:`grown_bounds`: the bounds of a system's next QP (calibrated, monitor, adaptation);
  :func:`batch_step_bounds`: every system's bounds of one batched step.
* :func:`safer_fallback`: where even the spatial rows are infeasible, the max-margin action or
  braking, whichever's predicted next state is safer.
* :func:`filtered_info`, :func:`unfiltered_info`: ``info["safety"]`` of a step with and without
  a QP (:class:`~ssp_gym.wrappers.stats.SafetyInfo`); :class:`BatchInfoRow`: one system's
  entries of a batched info.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ssp_gym.safety import Barrier, FilterResult, SafetyFilter
from ssp_gym.safety.filter_result import ACTIVE_TOL
from ssp_gym.wrappers.adapt import BoundAdapter
from ssp_gym.wrappers.core_parts import SystemState
from ssp_gym.wrappers.plant import Plant
from ssp_gym.wrappers.stats import SafetyInfo

__all__ = ["BatchInfoRow", "as_slice", "batch_step_bounds", "build_safety_filter", "check_action",
           "check_actions", "filtered_info", "grown_bounds", "safer_fallback", "unfiltered_info"]


def as_slice(indices: np.ndarray) -> slice | np.ndarray:
    """``indices`` as a slice when they are consecutive (cheaper to index with), else as
    they are."""
    idx = np.asarray(indices)
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def build_safety_filter(
    barriers: Sequence[Barrier], plant: Plant, action_low: np.ndarray, action_high: np.ndarray,
    *, gamma: float, robust: bool, sampled_data: str, curvature: float, solver: str,
) -> SafetyFilter:
    """The :class:`~ssp_gym.safety.SafetyFilter` of a safety layer (the per-env and the batched
    filter build theirs here): the plant's action entries of the env's action box, its bounds
    when ``robust``, the sampled-data handling of ``sampled_data``
    (:mod:`ssp_gym.wrappers.layer`)."""
    if sampled_data == "convex" and gamma * plant.dt > 1.0 + 1e-12:
        raise ValueError(
            f"sampled_data='convex' needs gamma * control_dt <= 1 (got gamma={gamma}, "
            f"dt={plant.dt}): lower gamma to <= {1.0 / plant.dt:g} or use "
            "sampled_data='drift_box'"
        )
    idx = plant.action_indices
    return SafetyFilter(
        barriers, action_low[idx], action_high[idx], gamma=gamma,
        e_sdot=plant.e_sdot if robust else None, e_s=plant.e_s if robust else None,
        dt=plant.dt if sampled_data == "drift_box" else 0.0, curvature=curvature,
        n_state=plant.n_state, solver=solver,
    )


def check_action(action: Any, shape: tuple[int, ...], invalid_action: str
                 ) -> tuple[np.ndarray, str | None]:
    """One action as floats and what is wrong with it (``None``: nothing): ``TypeError`` for a
    complex one, ``ValueError`` for a wrong shape or NaN / inf unless ``invalid_action`` is
    ``"brake"``."""
    if not (type(action) is np.ndarray and action.dtype.kind == "f") and np.iscomplexobj(
            action):
        raise TypeError(f"action must be real, got a complex array {action!r}")
    a = np.asarray(action, dtype=np.float64)
    # the common case in two cheap tests (a finite sum has no NaN or inf)
    if a.shape == shape and math.isfinite(sum(a.tolist())):
        return a, None
    if a.shape != shape:
        invalid = f"action must have shape {shape}, got {a.shape}"
    elif not np.all(np.isfinite(a)):
        invalid = f"action contains NaN or inf: {a.tolist()}"
    else:  # pragma: no cover - a finite array whose sum overflows
        return a, None
    if invalid_action == "raise":
        raise ValueError(invalid + " (the safety filter never passes such an action)")
    return a, invalid


def check_actions(actions: Any, n: int, shape: tuple[int, ...], invalid_action: str
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A batch of ``n`` actions as floats and which are NaN / inf (:func:`check_action`'s rules;
    a batch of the wrong shape always raises)."""
    if np.iscomplexobj(actions):
        raise TypeError("actions must be real, got a complex array")
    a = np.asarray(actions, dtype=np.float64)
    want = (n,) + shape
    if a.shape != want:
        raise ValueError(f"actions must have shape {want}, got {a.shape} (the safety "
                         "filter never passes such an action)")
    bad = ~np.all(np.isfinite(a), axis=1)
    if np.any(bad) and invalid_action == "raise":
        raise ValueError(f"the actions of sub-envs {np.flatnonzero(bad).tolist()} contain "
                         "NaN or inf (the safety filter never passes such an action)")
    return a, bad


def grown_bounds(plant: Plant, adapter: BoundAdapter | None, monitored: Any,
                 monitor_map: np.ndarray | None
                 ) -> tuple[np.ndarray | None, np.ndarray | None, float, bool]:
    """The bounds of a system's next QP: the calibrated ones, grown to what an uncertainty
    monitor observed (``monitored``: its ``(e_sdot, e_s)``, read at ``monitor_map``; never
    shrunk) and to the bound adaptation's (:mod:`ssp_gym.wrappers.adapt`). Returns
    ``e_sdot``, ``e_s``, the actuator gain and whether the bounds are above the calibrated
    ones."""
    e_sdot, e_s = plant.e_sdot, plant.e_s
    inflated = False
    if monitored is not None:
        m_sdot, m_s = monitored
        if m_sdot is not None:
            grown = m_sdot[monitor_map] if e_sdot is None else np.maximum(e_sdot,
                                                                          m_sdot[monitor_map])
            inflated |= e_sdot is None or bool(np.any(grown > e_sdot))
            e_sdot = grown
        if m_s is not None:
            grown = m_s[monitor_map] if e_s is None else np.maximum(e_s, m_s[monitor_map])
            inflated |= e_s is None or bool(np.any(grown > e_s))
            e_s = grown
    gain = 1.0
    if adapter is not None and adapter.inflated:
        e_sdot = adapter.e_sdot if e_sdot is None else np.maximum(e_sdot, adapter.e_sdot)
        e_s = adapter.e_s if e_s is None else np.maximum(e_s, adapter.e_s)
        gain = adapter.gain
        inflated = True
    return e_sdot, e_s, gain, inflated


def filtered_info(sys: SystemState, nominal: np.ndarray, applied: np.ndarray,
                  intervened: bool, result: FilterResult, escaped: bool,
                  e_sdot: np.ndarray | None, e_s: np.ndarray | None, gain: float) -> SafetyInfo:
    """``info["safety"]`` of one system's filtered step (:class:`~ssp_gym.wrappers.stats.
    SafetyInfo` documents the keys): ``result`` is its QP's, ``e_sdot``, ``e_s``, ``gain`` the
    bounds its rows used; padding rows of a batch (``sys.real``) read ``nan`` / inactive."""
    values = result.barrier_values
    residual = result.residual
    sel = sys.spatial
    spatial = values if sel is None else values[sel]
    real = sys.real
    active = residual >= -ACTIVE_TOL
    if real is not None:
        values = np.where(real, values, math.nan)
        active &= real
    return {
        "nominal_action": nominal,
        "action": applied,
        "intervened": intervened,
        "status": result.status,
        "fallback": result.fallback,
        "qp_status": result.qp_status,
        "method": "closed_form" if result.qp_status == "closed_form" else "proxsuite",
        "barrier_values": values,
        # a Python min over the few rows is cheaper than numpy's reduction
        "min_spatial_barrier": min(spatial.tolist()) if spatial.size else math.inf,
        "next_min_spatial_barrier": math.nan,
        "active": active,
        "slack": result.slack,
        "max_violation": (max(residual.tolist()) if sel is None
                          else (max(residual[sel].tolist()) if sel.size else 0.0)),
        "deadlock_escape": escaped,
        "e_sdot": None if e_sdot is None else e_sdot.copy(),
        "e_s": None if e_s is None else e_s.copy(),
        "bounds_inflated": sys.inflated,
        "gain_max": gain,
        "identification": None,  # after the step (FilterCore.observe)
    }


def unfiltered_info(sys: SystemState, nominal: np.ndarray, applied: np.ndarray, status: str,
                    fallback: str | None, n_rows: int, n_behavioural: int,
                    e_sdot: np.ndarray | None, e_s: np.ndarray | None,
                    gain: float) -> SafetyInfo:
    """``info["safety"]`` of a step without a QP: braked (``status="fallback"``, ``fallback``
    ``"invalid_action"`` or ``"unsafe_start"``) or not stepped (``"autoreset"``)."""
    return {
        "nominal_action": nominal, "action": applied, "intervened": status != "autoreset",
        "status": status, "fallback": fallback, "qp_status": "not_solved",
        "method": "closed_form", "barrier_values": np.full(n_rows, math.nan),
        "min_spatial_barrier": math.nan, "next_min_spatial_barrier": math.nan,
        "active": np.zeros(n_rows, dtype=bool), "slack": np.zeros(n_behavioural),
        "max_violation": math.nan, "deadlock_escape": False,
        "e_sdot": None if e_sdot is None else e_sdot.copy(),
        "e_s": None if e_s is None else e_s.copy(),
        "bounds_inflated": sys.inflated, "gain_max": gain,
        "identification": None,  # after the step (FilterCore.observe)
    }


class BatchInfoRow:
    """System ``i``'s entries of a batched ``info["safety"]`` as a per-system dict (the check
    after the step reads them and writes ``status``)."""

    __slots__ = ("info", "i")

    def __init__(self, info: dict[str, Any], i: int) -> None:
        self.info, self.i = info, i

    def __getitem__(self, key: str) -> Any:
        return self.info[key][self.i]

    def __setitem__(self, key: str, value: Any) -> None:
        self.info[key][self.i] = value


def batch_step_bounds(systems: Sequence[SystemState], plant: Plant, robust: bool,
                      corrected: Mapping[int, tuple]) -> dict[str, Any]:
    """Each system's bounds and gain for one batched step as the batched rows take them: the
    base bounds, grown where an identified correction is in force (``corrected``: system index
    -> its :meth:`~ssp_gym.wrappers.online.OnlineIdentification.qp_inputs`;
    :func:`~ssp_gym.wrappers.online.identified_bounds`); zeros where a system has none, nothing
    where every system is at the calibrated bounds (the single filter's own)."""
    if not robust:
        return {}
    if not corrected and all(sys.e_sdot is plant.e_sdot and sys.e_s is plant.e_s
                             and sys.gain == 1.0 for sys in systems):
        return {}  # every system at the calibrated bounds: the single filter's own
    n_state = plant.n_state
    e_sdot = [sys.e_sdot for sys in systems]
    e_s = [sys.e_s for sys in systems]
    gains = [sys.gain for sys in systems]
    for i, out in corrected.items():
        radius, gain_max = out[6], out[7]
        if radius.any():
            e_s[i] = (np.zeros(radius.shape) if e_s[i] is None else e_s[i]) + radius
        gains[i] = max(gains[i], gain_max)
    bounds: dict[str, Any] = {}
    for name, values in (("e_sdot", e_sdot), ("e_s", e_s)):
        if any(v is not None for v in values):
            bounds[name] = np.stack([np.zeros(n_state) if v is None else v for v in values])
    g = np.array(gains, dtype=np.float64)
    if np.any(g != 1.0):
        bounds["gain_max"] = g
    return bounds


def safer_fallback(result: FilterResult, s: np.ndarray, f: np.ndarray, g: np.ndarray,
                   gain: float, dt: float, rows: Any,
                   spatial_min: Callable[[np.ndarray], float]) -> FilterResult:
    """Of the max-margin fallback ``result`` and braking (zero in the QP's action, clipped to
    the box of ``rows``), the one whose predicted next state keeps the larger smallest spatial
    barrier (``spatial_min``: that value at a state).

    When even the spatial rows are infeasible (bounds inflated past what any action can
    certify), the max-margin action minimises the worst *linearised* row violation, which
    under large bounds can trade one barrier against another and step into a zone (a 2x
    faster plant: 10 mm steps, the tool 2.5 mm from the guard band). Each candidate is rolled
    one control period ``dt`` through the model, ``s + dt (f + k g a)`` at the gains ``k = 1``
    and ``gain`` (the tolerance in force), and the spatial barriers evaluated there exactly;
    the max-margin action stays unless braking's worse case is safer."""
    if not dt > 0:
        return result
    brake = np.minimum(np.maximum(np.zeros_like(result.action), rows.low), rows.high)
    gains = (1.0,) if not gain > 1.0 else (1.0, float(gain))

    def worst(a: np.ndarray) -> float:
        control = g @ a
        return min(spatial_min(s + dt * (f + k * control)) for k in gains)

    if worst(brake) > worst(result.action):
        return dataclasses.replace(result, action=brake, fallback="zero")
    return result
