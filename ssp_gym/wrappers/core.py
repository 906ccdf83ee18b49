"""The safety filter's core: one implementation for one env or for a batch of sub-envs.

:class:`FilterCore` is what :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (one system) and
:class:`~ssp_gym.wrappers.VectorSafetyFilter` (``N`` sub-envs) are thin shells over, as
Gymnasium's per-env and vector wrappers are over one function. A shell reads the env's contract
(:class:`ssp_gym.safety.SafetyEnv`; through ``get_attr`` / ``call`` for a vector env), builds
each system's barriers and steps the env; the core does everything else, once:

* the action checks (complex, shape, NaN; ``invalid_action="raise" | "brake"``) and the
  clip to the action box;
* the unsafe-start check (``unsafe_start``), the mismatch prior
  (:func:`~ssp_gym.wrappers.adapt.mismatch_prior`);
* the bounds of every QP, per system: calibrated, grown to an
  :class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper`'s observations (``monitor=``) and to
  the system's own :class:`~ssp_gym.wrappers.adapt.BoundAdapter`;
* the QP: one :class:`~ssp_gym.safety.SafetyFilter` (``n_systems=None``: the compiled
  single-system hot path, :meth:`~ssp_gym.safety.SafetyFilter.filter_arrays`) or one
  :class:`~ssp_gym.safety.BatchSafetyFilter` call for all systems (``n_systems=N``);
* the deadlock escape (:mod:`ssp_gym.wrappers.escape`), per system;
* where even the spatial rows are infeasible, the choice between the max-margin fallback and
  braking by the predicted next state (:func:`~ssp_gym.wrappers.core_step.safer_fallback`);
* the check after the step: the spatial barriers at the measured state or the env's collision
  set ``status = "violated"`` (warned once per episode per system);
* ``info["safety"]`` (:class:`~ssp_gym.wrappers.stats.SafetyInfo`; arrays over the systems in
  batched mode) and the episode statistics.

Shapes: with ``n_systems=None`` the arrays have no batch axis (an action ``(m,)``, a state
``(n,)``), as for a single env; with ``n_systems=N`` every array has a leading ``N`` axis.

Protocol, per episode and step (the shells' ``reset`` and ``step``)::

    core.reset(states, barriers)          # barriers: {system: [Barrier, ...]}
    applied, safety = core.certify(actions)
    ... the env applies ``applied`` ...
    core.set_barriers(changed)            # (only if the zones changed during the step)
    core.observe(next_states, collision)  # completes ``safety`` ("violated", statistics)

Where the rest of the filter plugs in (each in one place):

* **Plant identification** (:mod:`ssp_gym.wrappers.online`): each system may carry an
  :class:`~ssp_gym.wrappers.online.OnlineIdentification` (``tracking=``, one per system, made by
  the shell with :func:`~ssp_gym.wrappers.online.make_identification`). While it is
  ``active`` it gives the QP its state (the observer's estimate, rolled forward over the queued
  actions under a delay), the corrected ``f``, ``g``, Jacobians, the nominal in the QP's action
  variable, the growth of the state box and the gain tolerance
  (:func:`~ssp_gym.wrappers.online.identified_bounds` on the system's base bounds); it maps
  the QP's action back (``applied``), records every step and, after it, feeds the bound
  adaptation in place of the plain residual (``observe``); ``info["safety"]["identification"]``
  is its report. Otherwise the system is filtered exactly as without it.
* **Moving zones** (:mod:`ssp_gym.wrappers.moving_zones`): the shells' zone followers read the
  env and move the rows of the core's filters in place (:attr:`FilterCore.filter`, the batch's
  ``single``, :meth:`FilterCore.system_barriers`); :meth:`FilterCore.set_barriers` is the one
  entry for new barriers of some systems (in batched mode it replaces per-system members of
  the rows, rebuilding only when the number of rows changes).
* **Info**: :func:`~ssp_gym.wrappers.core_step.filtered_info` and
  :func:`~ssp_gym.wrappers.core_step.unfiltered_info` assemble ``info["safety"]`` per system
  (:func:`~ssp_gym.wrappers.stats.stack_infos` stacks a batch's); :meth:`FilterCore.observe`
  completes it after the step.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ssp_gym.safety import Barrier, BatchSafetyFilter, FilterResult, SafetyFilter
from ssp_gym.safety.batch import evaluate_batch
from ssp_gym.safety.filter_result import CHANGE_TOL
from ssp_gym.wrappers.adapt import BoundAdapter, mismatch_prior
from ssp_gym.wrappers.core_parts import BatchSystemRows, SystemState, batch_rows
from ssp_gym.wrappers.core_step import (
    BatchInfoRow,
    as_slice,
    batch_step_bounds,
    build_safety_filter,
    check_action,
    check_actions,
    filtered_info,
    grown_bounds,
    safer_fallback,
    unfiltered_info,
)
from ssp_gym.wrappers.online import OnlineIdentification, identified_bounds
from ssp_gym.wrappers.options import FilterOptions
from ssp_gym.wrappers.plant import Plant
from ssp_gym.wrappers.stats import SafetyInfo, stack_infos

__all__ = ["FilterCore", "MonitorSource", "build_safety_filter"]

#: Per-system ``(e_sdot, e_s)`` an uncertainty monitor observed (``None`` entries: none).
MonitorSource = Callable[[], Sequence[tuple[np.ndarray | None, np.ndarray | None]]]


class FilterCore:
    """The safety filter of one system (``n_systems=None``) or of a batch (module docstring).

    Args:
        plant: the resolved model, state reader and action map
            (:func:`~ssp_gym.wrappers.plant.resolve_plant`).
        options: the (group's) :class:`~ssp_gym.wrappers.options.FilterOptions`.
        action_low, action_high: one env's action box (full env action vectors).
        n_systems: ``None`` for one env (unbatched arrays), or the number of sub-envs.
        backend: the :class:`~ssp_gym.safety.BatchSafetyFilter` backend (batched mode).
        monitor: a callable returning each system's monitored ``(e_sdot, e_s)`` (on the
            monitor's state), read before every QP; ``monitor_map`` says where the filter's
            state entries sit in it.
        tracking: each system's plant identification (module docstring; ``None`` entries or
            ``None``: none).
        owner: how warnings and errors name the filtered env(s).
    """

    def __init__(
        self, plant: Plant, options: FilterOptions, action_low: np.ndarray,
        action_high: np.ndarray, n_systems: int | None = None, *,
        backend: str = "closed_form", monitor: MonitorSource | None = None,
        monitor_map: np.ndarray | None = None,
        tracking: Sequence[OnlineIdentification | None] | None = None,
        owner: str = "this env",
    ) -> None:
        if n_systems is not None and n_systems < 1:
            raise ValueError(f"n_systems must be None or >= 1, got {n_systems}")
        self.plant = plant
        self.options = options
        #: The deadlock escape's switch (``"auto"``: on for one arm, off on several).
        self._escape_on = (plant.arm_blocks is None if options.escape_deadlock == "auto"
                           else bool(options.escape_deadlock))
        self.batched = n_systems is not None
        self.n = 1 if n_systems is None else int(n_systems)
        self.backend = backend
        self.monitor = monitor
        self.monitor_map = monitor_map
        self.robust = options.robust
        self._record_timing = options.record_timing
        self._invalid_action = options.invalid_action
        self._low = np.asarray(action_low, dtype=np.float64)
        self._high = np.asarray(action_high, dtype=np.float64)
        self._act_shape = self._low.shape
        self._idx = plant.action_indices
        self._sel = as_slice(plant.action_indices)
        self._brake = np.clip(0.0, self._low[self._idx], self._high[self._idx])
        if plant.mismatch:
            warnings.warn(
                f"safety filter: the dynamics model was not fitted on {owner} ("
                + "; ".join(plant.mismatch) + "); allow_model_mismatch=True: filtering with "
                "adaptive error bounds", RuntimeWarning, stacklevel=4)
        adapt = (options.adapt_bounds or bool(plant.mismatch)) and self.robust and plant.dt > 0
        difference = getattr(plant.model, "difference", None)
        if len(getattr(plant.model, "angle_dims", (None,))) == 0:
            difference = None  # no angle to wrap: plain subtraction, the same numbers
        e_sdot0 = plant.e_sdot if self.robust else None
        e_s0 = plant.e_s if self.robust else None
        self.systems = [
            SystemState(i, BoundAdapter(plant.e_sdot, plant.e_s, plant.dt, plant.n_state,
                                        difference) if adapt else None, e_sdot0, e_s0)
            for i in range(self.n)
        ]
        if tracking is not None:
            if len(tracking) != self.n:
                raise ValueError(f"tracking needs one entry per system ({self.n}), got "
                                 f"{len(tracking)}")
            for sys, t in zip(self.systems, tracking):
                sys.tracking = t
        #: The single-system filter (``n_systems=None``) or the batched one.
        self.filter: SafetyFilter | None = None
        self.batch: BatchSafetyFilter | None = None
        self._members: list[list[Barrier]] = [[] for _ in range(self.n)]
        self._all_spatial = True
        self._real: np.ndarray | None = None
        self._info: Any = None  # the last certify()'s info, completed by observe()

    # ------------------------------------------------------------------ barriers
    def set_barriers(self, barriers: Mapping[int, Sequence[Barrier]]) -> None:
        """Give systems new barriers (``{system: barriers}``): a new episode's zones, zones
        changed by ``set_nogo``, or zones that move. One system: a new filter over them (the
        bounds in force are re-applied before its first QP); a batch: the systems' members of
        the rows are replaced (the rows are rebuilt only when the number of rows changes)."""
        if not self.batched:
            bars = list(barriers[0])
            if not bars:
                raise ValueError(
                    "the safety layer has nothing to enforce: the env publishes no zones or "
                    "workspace (ssp_gym.safety.SafetyEnv) and no barriers were given (pass "
                    "barriers=...)")
            o = self.options
            self.filter = filt = build_safety_filter(
                bars, self.plant, self._low, self._high, gamma=o.gamma, robust=self.robust,
                sampled_data=o.sampled_data, curvature=o.curvature, solver=o.solver)
            sys = self.systems[0]
            spatial = ~filt.behavioural
            self._all_spatial = bool(spatial.all())
            sys.spatial = None if self._all_spatial else np.flatnonzero(spatial)
            sys.rows = filt
            sys.escape.bind(filt, self._escape_on, self.plant.arm_blocks)
            # a new filter starts from the calibrated bounds: re-apply any inflation
            sys.e_sdot, sys.e_s, sys.gain = filt.e_sdot, filt.e_s, 1.0
            sys.dirty = sys.inflated or (sys.adapter is not None and sys.adapter.inflated)
            return
        for i, bars in barriers.items():
            self._members[int(i)] = list(bars)
        if not any(self._members):
            raise ValueError("the safety layer has nothing to enforce: no sub-env has a zone, "
                             "a workspace or a barrier")
        rows, real, spatial = batch_rows(self._members)
        batch = self.batch
        if batch is None or len(rows) != batch.r or np.any(
                spatial != ~batch.single.behavioural):
            o = self.options
            single = build_safety_filter(
                rows, self.plant, self._low, self._high, gamma=o.gamma, robust=self.robust,
                sampled_data=o.sampled_data, curvature=o.curvature, solver=o.solver)
            self.batch = batch = BatchSafetyFilter(single, self.n, backend=self.backend)
            changed = range(self.n)
        else:
            changed = [int(i) for i in barriers]
            for row, new in zip(batch.single.barriers, rows):
                for i in changed:
                    row.set(i, new.members[i])
        self._real = real
        for i in changed:
            sys = self.systems[i]
            members = [row.members[i] for row in batch.single.barriers]
            sys.rows = BatchSystemRows(batch, i, members)
            sys.real = None if real[i].all() else real[i]
            sys.spatial = np.flatnonzero(spatial & real[i])
            sys.escape.bind(sys.rows, self._escape_on)

    # ------------------------------------------------------------------ episodes
    def reset(self, states: np.ndarray, barriers: Mapping[int, Sequence[Barrier]],
              which: np.ndarray | None = None) -> dict[int, str]:
        """Start new episodes at the measured ``states`` (all of them, or the systems in the
        mask ``which``) with ``barriers`` (``{system: barriers}`` for those systems).

        Raises ``ValueError`` when an episode starts inside a zone or its guard band and
        ``unsafe_start="raise"``; with ``"brake"`` that system brakes for the episode and the
        returned ``{system: message}`` says why."""
        idx = range(self.n) if which is None else np.flatnonzero(which).tolist()
        for i in idx:
            sys = self.systems[i]
            sys.start()
            sys.e_sdot, sys.e_s, sys.gain = self.plant_bounds()
        self.set_barriers(barriers)
        out: dict[int, str] = {}
        if not self.batched:
            s = np.asarray(states, dtype=np.float64)
            values = self.filter.barrier_values(s)
            self._start(self.systems[0], s, values, self.filter.action_bound, out)
        else:
            states = np.asarray(states, dtype=np.float64)
            values = self._batch_values(states)
            for i in idx:
                self._start(self.systems[i], states[i], values[i],
                            self.batch.single.action_bound, out)
        return out

    def _start(self, sys: SystemState, s: np.ndarray, values: np.ndarray,
               action_bound: np.ndarray, out: dict[int, str]) -> None:
        sys.state = s
        tracking = sys.tracking
        identified = tracking is not None and tracking.identify
        if sys.adapter is not None and self.plant.mismatch and not identified:
            # a plant the model is known not to fit: no step may rely on the calibrated bounds
            # (with identification its actuator prior covers it: ssp_gym.wrappers.online)
            sys.adapter.reset(mismatch_prior(self.plant.model, s, action_bound))
            sys.dirty = True
        if tracking is not None:
            tracking.reset(s, mismatch=bool(self.plant.mismatch))
        spatial = values if sys.spatial is None else values[sys.spatial]
        worst = min(spatial.tolist()) if spatial.size else math.inf
        if worst < 0:
            masked = values.copy()
            if sys.spatial is not None:  # the worst spatial row (padding, behavioural: not)
                masked[np.setdiff1d(np.arange(values.size), sys.spatial)] = np.inf
            k = int(np.argmin(masked))
            who = f"sub-env {sys.index}'s episode" if self.batched else "the episode"
            msg = (f"{who} starts inside a no-go zone or its guard band (barrier "
                   f"{sys.rows.barriers[k]!r} = {worst:.3g} < 0 at state "
                   f"{np.round(s, 4).tolist()}); move the zone or the start")
            if self.options.unsafe_start == "raise":
                raise ValueError(msg)
            sys.braking = True
            out[sys.index] = msg

    def plant_bounds(self) -> tuple[np.ndarray | None, np.ndarray | None, float]:
        """The calibrated bounds every episode starts from (``None`` when not robust)."""
        if not self.robust:
            return None, None, 1.0
        return self.plant.e_sdot, self.plant.e_s, 1.0

    # ------------------------------------------------------------------ hooks
    def system_barriers(self, i: int = 0) -> list[Barrier]:
        """System ``i``'s barriers in the order of its filter's rows (in batched mode the
        members of the rows, padding rows as :class:`~ssp_gym.safety.InactiveBarrier`)."""
        return list(self.systems[i].rows.barriers)

    def _measured(self, sys: SystemState) -> np.ndarray:
        s = sys.state
        if s is None:
            raise ValueError(f"the measured state could not be read after the last step "
                             f"({sys.error}); the filter cannot certify an action")
        return s

    # ------------------------------------------------------------------ bounds
    def _update_bounds(self, sys: SystemState, monitored: Any) -> None:
        """Give ``sys``'s next QP its bounds (:func:`~ssp_gym.wrappers.core_step.grown_bounds`):
        on the single filter, and kept per system (the base an identification's step bounds
        grow from, the batched rows' bounds)."""
        e_sdot, e_s, gain, sys.inflated = grown_bounds(self.plant, sys.adapter, monitored,
                                                       self.monitor_map)
        filt = self.filter
        if filt is not None:
            if filt.gain_max != gain:
                filt.gain_max = gain
            filt.e_sdot = e_sdot
            filt.e_s = e_s
            if e_s is not None and np.any(e_s > 0):
                filt.needs_jacobian = True
        sys.e_sdot, sys.e_s, sys.gain = e_sdot, e_s, gain
        sys.dirty = False

    # ------------------------------------------------------------------ the step
    def certify(self, actions: Any, skip: np.ndarray | None = None) -> tuple[np.ndarray, Any]:
        """The actions to apply for the nominal ``actions`` and ``info["safety"]`` (to be
        completed by :meth:`observe`). ``skip`` (batched): systems the vector env resets
        instead of stepping (their action passes through, ``status == "autoreset"``)."""
        if self.batched:
            return self._certify_batch(actions, skip)
        # one system: the hot path (a float array of the right shape and finite is the common
        # case, tested cheaply; anything else goes through check_action)
        sys = self.systems[0]
        if (type(actions) is np.ndarray and actions.dtype.kind == "f"
                and actions.shape == self._act_shape and math.isfinite(sum(actions.tolist()))):
            a, invalid = np.asarray(actions, dtype=np.float64), None
        else:
            a, invalid = check_action(actions, self._act_shape, self._invalid_action)
        if invalid is not None or sys.braking:
            applied, safety = self._no_qp(sys, a, invalid)
        else:
            monitored = self.monitor()[0] if self.monitor is not None else None
            nominal = np.minimum(np.maximum(a, self._low), self._high)  # = np.clip
            s = sys.state if sys.state is not None else self._measured(sys)
            if self.robust and (sys.dirty or monitored is not None):
                self._update_bounds(sys, monitored)
            filt = self.filter
            a_des = nominal[self._sel]
            tracking = sys.tracking
            # the dynamics are evaluated here (not in filt.filter) so that the deadlock escape
            # and the adaptation can reuse f and g, and its second QP the rows (filt.refilter)
            if tracking is not None and tracking.active:  # the identified correction
                s, a_des, f, g, df, dg, radius, gain_max = tracking.qp_inputs(s, a_des, True)
                identified_bounds(filt, sys.e_s, sys.gain, radius, gain_max)
            elif filt.needs_jacobian:
                f, g, df, dg = self.plant.model.fg_jacobian(s)
            else:
                (f, g), df, dg = self.plant.model.fg(s), None, None
            result = filt.filter_arrays(s, a_des, f, g, df, dg)
            applied, safety = self._finish(sys, nominal, s, f, g, result, filt.e_sdot, filt.e_s,
                                           filt.gain_max)
        if self._record_timing:
            safety["solve_time"] = sys.solve_time
        self._info = safety
        return applied, safety

    def _certify_batch(self, actions: Any, skip: np.ndarray | None) -> tuple[np.ndarray, Any]:
        """:meth:`certify` for a batch."""
        a, bad = check_actions(actions, self.n, self._act_shape, self._invalid_action)
        n = self.n
        skip = np.zeros(n, dtype=bool) if skip is None else np.asarray(skip, dtype=bool)
        monitored = self.monitor() if self.monitor is not None else None
        nominal = np.minimum(np.maximum(np.where(bad[:, None], 0.0, a), self._low), self._high)
        out = self._filter_batch(nominal, bad, skip, monitored)
        applied = np.stack([o[0] for o in out])
        safety = stack_infos([o[1] for o in out])
        if self._record_timing:
            safety["solve_time"] = np.array([s.solve_time for s in self.systems])
        self._info = safety
        return applied, safety

    def _filter_batch(self, nominal: np.ndarray, bad: np.ndarray, skip: np.ndarray,
                      monitored: Any) -> list[tuple[np.ndarray, SafetyInfo]]:
        """Every system's QP in one batched call, then each system's escape and info."""
        batch = self.batch
        systems = self.systems
        states = np.empty((self.n, self.plant.n_state))
        a_des = nominal[:, self._idx]
        corrected: dict[int, tuple] = {}  # systems under an identified correction
        for sys in systems:
            i = sys.index
            if skip[i] or bad[i] or sys.braking or sys.state is None:
                # not certified this step: any finite state keeps the batch well-defined
                states[i] = 0.0 if sys.state is None else sys.state
                continue
            states[i] = self._measured(sys)
            mon = None if monitored is None else monitored[i]
            if self.robust and (sys.dirty or mon is not None):
                self._update_bounds(sys, mon)
            tracking = sys.tracking
            if tracking is not None and tracking.active:
                out = tracking.qp_inputs(states[i], a_des[i], True)
                states[i], a_des[i] = out[0], out[1]
                corrected[i] = out
        single = batch.single
        step_bounds = batch_step_bounds(systems, self.plant, self.robust, corrected)
        if corrected or ("e_s" in step_bounds and np.any(step_bounds["e_s"] > 0)):
            single.needs_jacobian = True  # a state box: the rows need the Jacobians
        if single.needs_jacobian:
            f, g, df, dg = evaluate_batch(self.plant.model.fg_jacobian, states)
        else:
            (f, g), df, dg = evaluate_batch(self.plant.model.fg, states), None, None
        for i, out in corrected.items():
            f[i], g[i], df[i], dg[i] = out[2:6]
        res = batch.filter_arrays(states, a_des, f, g, df, dg, **step_bounds)
        results = []
        for sys in systems:
            i = sys.index
            if skip[i]:
                results.append(self._no_qp(sys, nominal[i], None, status="autoreset"))
            elif bad[i] or sys.braking:
                results.append(self._no_qp(sys, nominal[i], "invalid" if bad[i] else None))
            else:
                sys.solve_time = res.solve_time
                # the bounds this system's rows used (for its info)
                e_sdot = step_bounds["e_sdot"][i] if "e_sdot" in step_bounds else sys.e_sdot
                e_s = step_bounds["e_s"][i] if "e_s" in step_bounds else sys.e_s
                gain = float(step_bounds["gain_max"][i]) if "gain_max" in step_bounds else 1.0
                results.append(self._finish(sys, nominal[i], states[i], f[i], g[i],
                                            batch.system_result(res, i), e_sdot, e_s, gain))
        return results

    def _finish(self, sys: SystemState, nominal: np.ndarray, s: np.ndarray, f: np.ndarray,
                g: np.ndarray, result: FilterResult, e_sdot: np.ndarray | None,
                e_s: np.ndarray | None, gain: float) -> tuple[np.ndarray, SafetyInfo]:
        """After a system's QP: the deadlock escape, the applied action (through the
        identified correction when it is in force), the step the adaptation and the
        identification check after it, the info."""
        if result.fallback == "max_margin":
            result = safer_fallback(result, s, f, g, gain, self.plant.dt, sys.rows,
                                    lambda x: self._spatial_min_at(sys, x))
        a_des = result.nominal
        intervened = max(map(abs, (result.action - a_des).tolist())) > CHANGE_TOL
        escaped = sys.escape.step(sys.rows, s, a_des, f, g, result, intervened)
        if escaped is not None:
            result, intervened = escaped, True
        applied = nominal.copy()
        tracking = sys.tracking
        if tracking is not None and tracking.active:
            applied[self._sel] = tracking.applied(result.action)
        else:
            applied[self._sel] = result.action
            if tracking is not None:
                tracking.record(s, f, g, result.action)
        if sys.adapter is not None:
            control = g @ result.action
            sys.transition = (s, f + control, control)
        if not self.batched:
            sys.solve_time = result.solve_time
        safety = filtered_info(sys, nominal, applied, intervened, result, escaped is not None,
                               e_sdot, e_s, gain)
        return applied, safety

    def _spatial_min_at(self, sys: SystemState, x: np.ndarray) -> float:
        """The smallest spatial barrier of ``sys``'s rows at state ``x``."""
        if not self.batched:
            return self.filter.min_spatial_value(x)
        states = np.stack([x if o is sys else (o.state if o.state is not None else x)
                           for o in self.systems])
        vals = self._batch_values(states)[sys.index]
        if sys.spatial is not None:
            vals = vals[sys.spatial]
        return min(vals.tolist()) if vals.size else math.inf

    def _no_qp(self, sys: SystemState, a: np.ndarray, invalid: str | None,
               status: str = "fallback") -> tuple[np.ndarray, SafetyInfo]:
        """A step without a QP: a braked one (an invalid action, ``"invalid_action"``; an
        episode started inside a zone, ``"unsafe_start"``: zero motion on the filtered entries)
        or, with ``status="autoreset"``, one the vector env ignores (passed through)."""
        sys.transition = None
        sys.solve_time = 0.0
        if status == "autoreset":
            nominal, fallback = a, None
            applied = a.copy()
        else:
            nominal = np.zeros(self._act_shape) if invalid is not None else np.clip(
                a, self._low, self._high)
            applied = nominal.copy()
            applied[self._idx] = self._brake
            fallback = "invalid_action" if invalid is not None else "unsafe_start"
            if sys.tracking is not None and sys.state is not None:
                sys.tracking.record(sys.state, None, None, applied[self._sel])
        filt = self.filter
        if filt is not None:
            e_sdot, e_s, gain, rows = filt.e_sdot, filt.e_s, filt.gain_max, filt
        else:
            e_sdot, e_s, gain, rows = sys.e_sdot, sys.e_s, sys.gain, self.batch.single
        safety = unfiltered_info(sys, nominal, applied, status, fallback, len(rows.barriers),
                                 rows.n_behavioural, e_sdot, e_s, gain)
        return applied, safety

    # ------------------------------------------------------------------ after the step
    def observe(self, next_states: Any, collision: Any, skip: np.ndarray | None = None,
                unknown: np.ndarray | None = None, error: str | None = None) -> None:
        """The measured states after the step and the env's collision flags: completes the
        info of the last :meth:`certify` (``next_min_spatial_barrier``, ``"violated"``,
        ``identification``), feeds the adaptation and the identification, counts the step in
        the episode statistics.

        One system: ``next_states`` ``None`` when the state could not be read (``error`` says
        why; the step reads ``"violated"`` and the next :meth:`certify` raises). Batched:
        ``skip`` as for :meth:`certify`; ``unknown`` marks systems whose state after the step is
        not known (a sub-env reset within the step without its final observation)."""
        safety = self._info
        if not self.batched:
            sys = self.systems[0]
            after = -math.inf
            if next_states is not None:
                s = next_states
                try:
                    after = self.filter.min_spatial_value(s)
                except ValueError:  # a measured state the barriers cannot be evaluated at
                    s = None
                sys.state = next_states
            else:
                s = None
                sys.state, sys.error = None, error
            self._observe(sys, s, after, bool(collision), safety)
            return
        n = self.n
        skip = np.zeros(n, dtype=bool) if skip is None else np.asarray(skip, dtype=bool)
        unknown = np.zeros(n, dtype=bool) if unknown is None else np.asarray(unknown, bool)
        states = np.asarray(next_states, dtype=np.float64)
        after = self._batch_values(states)
        for sys in self.systems:
            i = sys.index
            if skip[i]:
                continue
            sel = sys.spatial
            vals = after[i] if sel is None else after[i][sel]
            a_i = math.nan if unknown[i] else (min(vals.tolist()) if vals.size else math.inf)
            sys.state = states[i]
            view = BatchInfoRow(safety, i)
            self._observe(sys, None if unknown[i] else states[i], a_i, bool(collision[i]), view)
            safety["next_min_spatial_barrier"][i] = a_i

    def _observe(self, sys: SystemState, s: np.ndarray | None, after: float, collision: bool,
                 safety: Any) -> None:
        """One system's check after its step (``s``: its measured state, ``None``: unusable)."""
        transition, sys.transition = sys.transition, None
        tracking = sys.tracking
        if tracking is not None:
            if s is not None:  # feeds the adapter as below until a correction engages
                sys.dirty |= tracking.observe(transition, s, sys.adapter)
            safety["identification"] = tracking.report()  # what this step showed
        elif transition is not None and s is not None:
            sys.dirty |= sys.adapter.observe(transition[0], transition[1], s, transition[2])
        if not self.batched:
            safety["next_min_spatial_barrier"] = after
        status = safety["status"]
        if after < 0.0 or collision:
            status = safety["status"] = "violated"
            if not sys.warned:
                sys.warned = True
                who = f"sub-env {sys.index}'s" if self.batched else "the"
                warnings.warn(
                    f"safety filter: {who} measured state is inside a no-go zone or its guard "
                    f"band (smallest spatial barrier {after:.3g}, env collision={collision}); "
                    "the model or its error bounds do not hold for this env "
                    "(info['safety']['status'] == 'violated'; warned once per episode)",
                    RuntimeWarning, stacklevel=4)
        diff = safety["action"] - safety["nominal_action"]
        sys.stats.update(math.sqrt(float(diff @ diff)), bool(safety["intervened"]),
                         safety["min_spatial_barrier"], collision, status, sys.solve_time)

    def _batch_values(self, states: np.ndarray) -> np.ndarray:
        """``(N, r)`` every row's value per system (each state's barriers evaluated once: the
        rows of the next QP reuse them, :class:`~ssp_gym.safety.PerSystemBarrier`)."""
        rows = self.batch.single.barriers
        if not rows:
            return np.full((self.n, 0), np.inf)
        return np.stack([np.asarray(row.value(states)) for row in rows], axis=1)

    # ------------------------------------------------------------------ statistics
    def episode_stats(self, i: int = 0) -> dict[str, float | int]:
        """System ``i``'s statistics of the episode so far
        (:class:`~ssp_gym.wrappers.stats.EpisodeSafetyStats`)."""
        return self.systems[i].stats.as_dict()


