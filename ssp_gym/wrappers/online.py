"""Identify the plant online and give the safety filter's QP the corrected model.

:class:`OnlineIdentification` is what a safety layer keeps per filtered system to respond to
a model mismatch with a corrected model first (:mod:`ssp_gym.wrappers.identify`,
:mod:`ssp_gym.wrappers.correction`) and a state estimate under measurement noise
(:mod:`ssp_gym.wrappers.observer`), with bound inflation (:mod:`ssp_gym.wrappers.adapt`) as the
second response. Per step the layer calls

1. :meth:`~OnlineIdentification.qp_inputs` when :attr:`~OnlineIdentification.active` (else it
   filters exactly as without identification and calls :meth:`~OnlineIdentification.record`):
   the QP's state (the estimate rolled forward over the queued actions under a delay), the
   corrected ``f, g`` and Jacobians, the nominal in the QP's action variable, the growth of the
   state box and the gain tolerance;
2. :meth:`~OnlineIdentification.applied` with the QP's action: the action to send;
3. :meth:`~OnlineIdentification.observe` with the measured next state: it feeds the bound
   adapter (the model's residual as before while nothing is identified; the corrected model's
   once something is; the observer's innovation evidence while it runs) and the identifiers.

**When it engages (the nominal filter is unchanged).** The identifiers only start on evidence:
the first step whose residual exceeds the calibrated bounds (the bound adapter's own test), or
from the start when the plant is declared different (``allow_model_mismatch``), the noise is
declared (``obs_noise``) or a delay is fixed. They then replay the last :data:`HISTORY`
transitions, so nothing before the trigger is lost; started by a lone excursion, they stop again
after :data:`HISTORY` steps within the bounds that found nothing to correct. A correction
replaces the model only once the identification is confident the plant differs from it
(:mod:`~ssp_gym.wrappers.identify`: a delay on a likelihood ratio, a gain or pole beyond its
confidence interval and tolerance); the observer only once noise is detected or declared. Until
then the QP gets the model's own ``f, g`` at the measured state and the same bounds as without
identification, so a plant the model fits is filtered bit for bit as before.

**When a correction engages,** the bound adapter's window is re-evaluated: the recorded
transitions' residuals under the new correction replace those of the model, so the bounds
shrink back to what the corrected model misses instead of waiting for the window to age out.

**A declared mismatch** (``allow_model_mismatch``: the env's plant differs from the one the
model was fitted on, e.g. another step size or servo) starts from an *actuator* prior instead
of the bound adapter's additive one (:func:`~ssp_gym.wrappers.adapt.mismatch_prior`, a
derivative error as large as the model's full speed, which lets the QP move the tool only
where it moves away from every barrier, so that near a zone it never gets the excitation
that would identify the plant): every axis' gain lies in ``[1, MAX_GAIN]`` (the rows' gain
tolerance ``gain_max = MAX_GAIN``) until the identification narrows it to its confidence
interval, and what the prior does not cover (a weaker actuator, anything outside the model
class) shows in the residuals, which the bound adapter reads from the first step on. So the
first steps are covered for a plant up to ``MAX_GAIN`` times stronger per axis.

Assumptions, beyond those of the parts: the plant is in the model class of
:mod:`~ssp_gym.wrappers.identify` (a fixed delay of at most ``MAX_DELAY`` steps, a per-axis
gain and first-order lag, an additive error within ``e_sdot``); the queued actions are the
filter's own (nothing else commands the plant); the workspace box given is where the plant
clips its targets (transitions that may touch it teach nothing).
"""

from __future__ import annotations

from collections import deque
from typing import Any, NamedTuple

import numpy as np

from ssp_gym.wrappers.adapt import BoundAdapter
from ssp_gym.wrappers.correction import (
    PlantCorrection,
    corrected_dynamics,
    effective,
    from_virtual,
    predict,
    to_virtual,
)
from ssp_gym.wrappers.identify import (
    MAX_DELAY,
    MAX_GAIN,
    OTHER_LAGS,
    Z_CONF,
    ActuatorRLS,
    DelayEstimator,
    effective_command,
)
from ssp_gym.wrappers.observer import KalmanObserver, NoiseDetector
from ssp_gym.wrappers.options import check_action_delay, check_obs_noise

__all__ = ["HISTORY", "OnlineIdentification", "WALL_MARGIN", "identified_bounds",
           "make_identification"]

#: Transitions kept for replay when the identification starts or its correction changes.
HISTORY = 20
#: A transition teaches nothing when the plant may have aimed within this distance (metres)
#: of the workspace box during it (the env clips its targets there) ...
WALL_MARGIN = 0.001
#: ... counting an aim up to this factor beyond the step's measured motion (a servo that
#: covers two thirds of its target per step aims 1.5 times as far as it moves).
TARGET_REACH = 1.5
#: Large residuals read as measurement noise only where the identified actuator does not
#: explain them: some excited axis fits with a residual scale of at least this (``s2``).
NOISE_FIT_SCALE = 4.0


def make_identification(plant: Any, low: np.ndarray, high: np.ndarray, action_delay: Any,
                        obs_noise: Any, identify: bool,
                        workspace: tuple[np.ndarray, np.ndarray] | None
                        ) -> OnlineIdentification | None:
    """The identification of a filter's :class:`~ssp_gym.wrappers.plant.Plant` (its model's
    action box ``low``, ``high``; ``workspace``: where the env clips the tool tip, the first
    three state entries), or ``None`` where it has nothing to do (``identify`` off and nothing
    declared) or nothing to work with: without calibrated ``e_sdot`` (the scale of its tests)
    or a control period a declared delay or noise is refused (``ValueError``)."""
    if plant.e_sdot is None or not plant.dt > 0 or not np.all(plant.e_sdot > 0):
        if action_delay not in ("auto", 0) or obs_noise is not None:
            raise ValueError(
                "action_delay / obs_noise need a model with calibrated error bounds "
                "(e_sdot > 0 in every dimension) and a control period")
        return None
    if not identify and action_delay in ("auto", 0) and obs_noise is None:
        return None
    box = None
    n = plant.n_state
    if workspace is not None and n >= 3:
        box = (np.full(n, -np.inf), np.full(n, np.inf))
        box[0][:3], box[1][:3] = workspace
    return OnlineIdentification(plant.model, plant.dt, plant.e_sdot, plant.e_s, low, high,
                                action_delay=action_delay, obs_noise=obs_noise,
                                identify=identify, state_box=box)


def identified_bounds(filt: Any, e_s: np.ndarray | None, gain: float, radius: np.ndarray,
                      gain_max: float) -> None:
    """Set a :class:`~ssp_gym.safety.SafetyFilter`'s state box and gain tolerance for a step
    under the identified correction: the step's base ``e_s`` (calibrated or adapted) grown by
    ``radius`` (prediction error, observer radius) and the larger of the base gain tolerance
    and the correction's (assigning equal values keeps the filter's cached rows)."""
    filt.e_s = (np.zeros(radius.shape) if e_s is None else e_s) + radius if radius.any() else e_s
    filt.gain_max = max(gain, gain_max)
    if filt.e_s is not None and np.any(filt.e_s > 0):
        filt.needs_jacobian = True


class _Step(NamedTuple):
    """One recorded transition: measured state before and after, the model's ``f``, ``g`` at
    the first (``None`` until needed), the plant's command under the correction in force, the
    step's index in the episode and the applied actions ``a_t, a_{t-1}, ...`` (candidates)."""

    z: np.ndarray
    z1: np.ndarray
    f: np.ndarray | None
    g: np.ndarray | None
    u: np.ndarray
    t: int
    candidates: tuple[np.ndarray, ...]


class OnlineIdentification:
    """Identification, correction and observer of one filtered system (module docstring).

    Args:
        model: the filter's :class:`~ssp_gym.safety.ControlAffine` model.
        dt: the control period; e_sdot, e_s: the calibrated bounds ``(n,)``.
        low, high: the model's action box ``(m,)``.
        action_delay: ``"auto"`` (estimate 0..3 steps) or a fixed int.
        obs_noise: declared measurement noise (metres, standard deviation), or ``None``.
        identify: estimate at all (off: only a fixed delay and a declared noise are used).
        state_box: ``(low, high)`` ``(n,)`` where the plant clips its targets (``inf`` where
            nothing clips), or ``None``.
    """

    def __init__(self, model: Any, dt: float, e_sdot: np.ndarray, e_s: np.ndarray | None,
                 low: np.ndarray, high: np.ndarray, *, action_delay: Any = "auto",
                 obs_noise: Any = None, identify: bool = True,
                 state_box: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.model = model
        self.dt = float(dt)
        self.e_sdot = np.asarray(e_sdot, dtype=np.float64)
        self.e_s = None if e_s is None else np.asarray(e_s, dtype=np.float64)
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.m = self.low.size
        self.n = self.e_sdot.size
        self.a_bar = np.maximum(np.abs(self.low), np.abs(self.high))
        self.fixed_delay = check_action_delay(action_delay)
        self.obs_noise = check_obs_noise(obs_noise)
        self.identify = bool(identify)
        self.box = state_box
        # the model's angle-aware difference where it has angles (as the bound adapter uses)
        diff = getattr(model, "difference", None)
        self._difference = diff if len(getattr(model, "angle_dims", ()) or ()) else None
        self.delay_estimator = DelayEstimator(self.m, self.a_bar, fixed=self.fixed_delay)
        self.rls = ActuatorRLS(self.m, self.a_bar)
        self.noise = NoiseDetector(self.e_sdot, self.dt)
        self.observer = KalmanObserver(self.e_sdot, self.e_s, self.dt, self.obs_noise)
        # which state dimensions each action axis moves noticeably (for the prior's coverage)
        self._moves: np.ndarray | None = None
        self._history: deque[dict[str, Any]] = deque(maxlen=HISTORY)
        self.reset(None)

    # ------------------------------------------------------------------ episode
    def reset(self, z0: np.ndarray | None, mismatch: bool = False) -> None:
        """Start an episode at measured state ``z0``; ``mismatch``: the plant is declared
        different from the model (identification runs from the first step)."""
        m = self.m
        self.delay_estimator.reset()
        self.rls.reset()
        self.rls.fix_pole = False
        self.noise.reset()
        self.observer.engaged = False
        self._history.clear()
        self._actions: deque[np.ndarray] = deque([np.zeros(m)] * MAX_DELAY, maxlen=MAX_DELAY)
        self._u = np.zeros(m)          # the plant's command in the last step (lag state)
        self._e_prev = np.zeros(m)     # the last valid measured effective command
        self._prev_ok = np.ones(m, dtype=bool)
        self._pending: Any = None
        self._report: dict[str, Any] | None = None  # the cached report (nominal episodes)
        self._report_arrays: tuple[str, ...] = ()   # ... and its keys that hold arrays
        self._t = 0                    # transitions observed this episode
        self._identified = np.zeros(m, dtype=bool)   # axes whose gain is identified
        self._used = np.zeros(m, dtype=bool)         # axes whose estimate the correction uses
        self.mismatch = bool(mismatch) and self.identify
        fixed = self.fixed_delay or 0
        self.correction = PlantCorrection.model(m, fixed)
        if self.mismatch:  # the actuator prior (module docstring)
            top = np.full(m, MAX_GAIN)
            self.correction = PlantCorrection(fixed, np.ones(m), np.zeros(m), top, MAX_GAIN)
        #: whether something was declared (identification then runs for the whole episode)
        self._declared = mismatch or self.obs_noise is not None or fixed > 0
        self.running = self.identify and self._declared
        self._quiet = 0  # steps within the bounds since the last excursion
        if z0 is not None:
            _, g0 = self.model.fg(z0)
            self.rls.set_resolution(effective_command(np.zeros(self.n), g0, self.e_sdot)[1])
        if self.obs_noise is not None and z0 is not None:
            self.observer.start(z0)
            self.rls.fix_pole = True
        self.active = fixed > 0 or self.observer.engaged or self.mismatch
        self.changes = 0

    # ------------------------------------------------------------------ before the QP
    def qp_inputs(self, z: np.ndarray, a_des: np.ndarray, jacobian: bool):
        """The QP's ``(s, v_des, f, g, df, dg, radius, gain_max)`` under the current
        correction (module docstring): ``radius`` ``(n,)`` is what the state box grows by
        (prediction error and, with the observer, the estimate's ``e_s``), ``gain_max`` the
        rows' actuator-gain tolerance."""
        corr = self.correction
        base = self.observer.estimate if self.observer.engaged else z
        d = corr.delay
        if d > 0:
            f0, g0, df0, _ = self.model.fg_jacobian(base)
            queue = list(self._actions)[MAX_DELAY - d:]
            gain_sd = np.where(self._identified, self.rls.gain_std * Z_CONF, 0.0)
            s, u_before, radius = predict(self.model, corr, base, queue, self._u, self.low,
                                          self.high, self.dt, self.e_sdot, gain_sd, df0)
        else:
            s, u_before, radius = base, self._u, np.zeros(self.n)
            f0 = g0 = None
        if jacobian:
            f, g, df, dg = self.model.fg_jacobian(s)
        else:
            (f, g), df, dg = self.model.fg(s), None, None
        if f0 is None:
            f0, g0 = f, g
        f2, g2, df2, dg2 = corrected_dynamics(corr, u_before, f, g, df, dg)
        v_des = to_virtual(corr, a_des, self.low, self.high)
        if self.observer.engaged:
            radius = radius + self.observer.e_s
        self._pending = (base, f0, g0)
        return s, v_des, f2, g2, df2, dg2, radius, corr.gain_max

    def applied(self, v: np.ndarray) -> np.ndarray:
        """The model-space action to send for the QP's ``v`` (after :meth:`qp_inputs`)."""
        base, f0, g0 = self._pending
        a = from_virtual(self.correction, v)
        self._record(base, f0, g0, a)
        return a

    def record(self, z: np.ndarray, f: np.ndarray | None, g: np.ndarray | None,
               a: np.ndarray) -> None:
        """Record a step filtered without :meth:`qp_inputs` (state, the model's ``f, g`` there
        when evaluated, the applied model-space action)."""
        self._record(z, f, g, a)

    def _record(self, z: np.ndarray, f: np.ndarray | None, g: np.ndarray | None,
                a: np.ndarray) -> None:
        corr = self.correction
        queue = self._actions
        a = a.copy()
        if corr.is_model:  # the plant's command is the action (the nominal path, kept cheap)
            u = a
        else:
            in_effect = a if corr.delay == 0 else queue[MAX_DELAY - corr.delay]
            u = effective(corr, in_effect, self._u, self.low, self.high)
        candidates = (a, queue[2], queue[1], queue[0])            # a_t, a_{t-1}, ..., a_{t-3}
        queue.append(a)
        self._u = u
        self._pending = (z, f, g, u, candidates)

    # ------------------------------------------------------------------ after the step
    def observe(self, transition: tuple[np.ndarray, ...] | None, z1: np.ndarray,
                adapter: BoundAdapter | None) -> bool:
        """The step's outcome: ``transition`` is what the layer would have given the bound
        adapter (``(s, f + g a, g a)``, or ``None`` on a braked step), ``z1`` the measured
        state. Feeds the adapter (module docstring) and the identifiers; returns whether the
        adapter's bounds changed."""
        p, self._pending = self._pending, None
        if p is None or len(p) != 5:
            return False
        z0, f0, g0, u, candidates = p
        changed = False
        before = adapter.exceedances if adapter is not None else 0
        if not (self.active or self.observer.engaged):
            # the model's own residual, exactly as without identification
            if adapter is not None and transition is not None:
                changed = adapter.observe(transition[0], self._box_cut(transition[0],
                                          transition[1]), z1, transition[2])
        else:
            if f0 is None:
                f0, g0 = self.model.fg(z0)
            control = g0 @ u
            if self.observer.engaged:
                self.observer.step(f0 + control, z1)
                if adapter is not None:
                    changed = adapter.observe_residual(self.observer.excess(), control)
            elif adapter is not None and transition is not None:
                changed = adapter.observe(z0, self._box_cut(z0, f0 + control), z1, control)
        step = _Step(z0, z1, f0, g0, u, self._t, candidates)
        self._t += 1
        self._history.append(step)
        if not self.identify:
            return changed
        exceeded = adapter is not None and adapter.exceedances > before
        if not self.running and exceeded:
            self.running = True
            self._quiet = 0
            # the motion before the first recorded step is known only at the episode's start
            self._prev_ok = np.full(self.m, self._history[0].t == 0)
            for past in self._history:
                self._ingest(past)
        elif self.running:
            self._ingest(step)
            self._quiet = 0 if exceeded else self._quiet + 1
            if self._quiet >= HISTORY and not self._declared and self.correction.is_model \
                    and not self.observer.engaged:
                self._pause()  # a lone excursion: nothing was found, back to the model's path
                return changed
        else:
            return changed
        return self._decide(adapter) or changed

    def _pause(self) -> None:
        """Stop identifying after :data:`HISTORY` steps within the bounds that found nothing
        (the nominal path again; the next excursion replays the recorded steps)."""
        self.running = False
        self.delay_estimator.reset()
        self.rls.reset()
        self.noise.reset()
        self._report = None

    # ------------------------------------------------------------------ identification
    def _sigma_y(self) -> np.ndarray:
        if self.noise.detected or self.observer.engaged:
            noise = np.maximum(self.noise.noise_std, self.observer.noise_std
                               if self.observer.engaged else 0.0)
            return np.sqrt(self.e_sdot ** 2 + 2.0 * (noise / self.dt) ** 2)
        return self.e_sdot

    def _valid(self, step: _Step, delta: np.ndarray | None = None) -> np.ndarray:
        """Per state dimension, whether the step cannot have been clipped at the box (the box
        clips each dimension on its own): the measured motion, extended by ``TARGET_REACH``
        (where the plant aimed), stays ``WALL_MARGIN`` inside the box in the direction it
        went. A clipped target shows as a tool that stops short of it, near the wall, so the
        test needs no model of the plant. ``delta``: the step's :meth:`_delta` where the
        caller has it."""
        if self.box is None:
            return np.ones(self.n, dtype=bool)
        low, high = self.box
        z = step.z
        aim = z + TARGET_REACH * (self._delta(step) if delta is None else delta)
        return (aim - WALL_MARGIN >= low) & (aim + WALL_MARGIN <= high)

    def _box_cut(self, z0: np.ndarray, sdot_model: np.ndarray) -> np.ndarray:
        """The model's predicted derivative with the step it predicts cut at the box where
        the plant clips its targets: a motion the box stopped short is the env's known clip,
        not model error, so it must not inflate the bounds (a tool driven to a workspace
        wall would otherwise keep the robust rows grown for a whole window). Unchanged, and
        not copied, where the prediction stays inside the box."""
        if self.box is None:
            return sdot_model
        low, high = self.box
        pred = z0 + self.dt * sdot_model
        if ((pred >= low) & (pred <= high)).all():
            return sdot_model
        return (np.clip(pred, low, high) - z0) / self.dt

    def _delta(self, step: _Step) -> np.ndarray:
        """``z1 - z`` of a step, angles wrapped where the model has any."""
        return step.z1 - step.z if self._difference is None else self._difference(step.z1, step.z)

    def _filled(self, step: _Step) -> _Step:
        """``step`` with the model's ``f``, ``g`` at its state (evaluated once, when needed)."""
        if step.f is not None:
            return step
        f, g = self.model.fg(step.z)
        return step._replace(f=f, g=g)

    def _command(self, step: _Step, delta: np.ndarray | None = None,
                 valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The step's effective command and its deviations, from its valid dimensions only
        (``delta``, ``valid``: its :meth:`_delta` and :meth:`_valid` where the caller has
        them)."""
        if delta is None:
            delta = self._delta(step)
        if valid is None:
            valid = self._valid(step, delta)
        y = delta / self.dt - step.f
        return effective_command(y, step.g, self._sigma_y(), valid)

    def _ingest(self, step: _Step) -> None:
        """One recorded transition into the delay estimator, the RLS and the noise test."""
        self._report = None
        step = self._filled(step)
        delta = self._delta(step)          # each evaluated once per transition
        valid = self._valid(step, delta)
        e, sd = self._command(step, delta, valid)
        ok = np.isfinite(sd)
        # where the last step's command is unknown the lag's regressor is: leave those out
        sd_fit = np.where(self._prev_ok, sd, np.inf)
        e_prev = np.where(self._prev_ok, self._e_prev, 0.0)
        rls = self.rls
        if self.delay_estimator.update(e, sd_fit, e_prev, step.candidates, rls.gain_hi(),
                                       rls.pole_used()):
            self._replay()
        else:
            a = step.candidates[self.delay_estimator.delay]
            rls.update(a, e, e_prev, sd_fit, rls.excites(a, e, e_prev, sd_fit))
        # the noise test reads the residual of the model the filter used in that step
        if not self.observer.engaged and False not in valid.tolist():
            residual = delta / self.dt - step.f - step.g @ step.u
            if self.noise.update(residual):
                if not (self._a_lag_explains_it() or self._actuator_explains_it()):
                    self.observer.start(step.z1, self.noise.noise_std)
                    self.rls.fix_pole = True
                else:
                    self.noise.reset()
        self._e_prev = np.where(ok, e, 0.0)
        self._prev_ok = ok

    def _a_lag_explains_it(self) -> bool:
        """Whether another delay explains the window much better than the current one (then
        large alternating residuals are an unidentified delay, not noise)."""
        ssr = self.delay_estimator.ssr
        cur = self.delay_estimator.delay
        return bool(ssr[OTHER_LAGS[cur]].min() * 2.0 < ssr[cur])

    def _actuator_explains_it(self) -> bool:
        """Whether a gain or a lag fits the excited axes' motion (then large residuals are an
        actuator the model lacks, not noise)."""
        seen = self.rls.excited > 0
        return bool(seen.any() and np.all(self.rls.best_scale2[seen] < NOISE_FIT_SCALE))

    def _replay(self) -> None:
        """Re-run the RLS over the recorded transitions at the new delay."""
        self.rls.reset()
        fix = self.observer.engaged
        self.rls.fix_pole = fix
        d = self.delay_estimator.delay
        e_prev = np.zeros(self.m)
        prev_ok = np.full(self.m, bool(self._history) and self._history[0].t == 0)
        for step in self._history:
            step = self._filled(step)
            e, sd = self._command(step)
            sd_fit = np.where(prev_ok, sd, np.inf)
            ep = np.where(prev_ok, e_prev, 0.0)
            a = step.candidates[d]
            self.rls.update(a, e, ep, sd_fit, self.rls.excites(a, e, ep, sd_fit))
            prev_ok = np.isfinite(sd)
            e_prev = np.where(prev_ok, e, 0.0)

    def _decide(self, adapter: BoundAdapter | None) -> bool:
        """The correction from the current estimates; re-evaluate the adapter's window when it
        changed in structure. Returns whether the adapter's bounds changed."""
        rls = self.rls
        identified = rls.gain_identified()
        # an axis whose gain or lag was seen to differ keeps its estimate for the episode; the
        # other identified ones keep the model's (what they miss stays the bound adapter's)
        use = self._used | (identified & rls.differs())
        delay = self.delay_estimator.delay
        old = self.correction
        newly = bool((identified & ~self._identified).any())
        self._identified = identified
        if not (use.any() or delay != 0 or not old.is_model):
            if self.observer.engaged and not self.active:
                self.active = True
                return self._rebase(adapter)
            return False
        gain = np.where(use, rls.gain, 1.0)
        pole = np.where(use, rls.pole_used(), 0.0)
        hi = np.where(use, rls.gain + Z_CONF * rls.gain_std, 1.0)
        unseen = ~identified
        if use.any() and unseen.any():
            # an actuator fault seen on some axes is assumed on the axes not yet identified
            # (a common gain): they take the median gain, with the largest upper bound
            gain = np.where(unseen, float(np.median(rls.gain[use])), gain)
            hi = np.where(unseen, float(hi[use].max()), hi)
        tol = float(np.max(hi / gain))
        if self.mismatch and unseen.any():  # the declared plant: its prior where unknown
            tol = max(tol, MAX_GAIN / float(gain[unseen].min()))
        corr = PlantCorrection(delay, gain, pole, hi, max(tol, 1.0), rls.unclipped & use)
        structural = (not self.active or delay != old.delay or bool((use & ~self._used).any())
                      or newly)
        self.correction = corr
        self._used = use
        self.active = True
        if structural:
            self.changes += 1
            return self._rebase(adapter)
        return False

    def _rebase(self, adapter: BoundAdapter | None) -> bool:
        """Replace the adapter's window by the recorded transitions' residuals under the
        current correction (zeros while the observer runs: its evidence starts now)."""
        if adapter is None:
            return False
        corr = self.correction
        rows = []
        if not self.observer.engaged:
            u = np.zeros(self.m)
            for step in self._history:
                step = self._filled(step)
                u = effective(corr, step.candidates[corr.delay], u, self.low, self.high)
                sdot = self._delta(step) / self.dt
                rows.append(np.abs(sdot - self._box_cut(step.z, step.f + step.g @ u)))
        # a mismatch prior stays where an acting axis is not identified yet
        keep = (~self._covered(self._filled(self._history[-1]).g if self._history else None)
                if adapter.keep_quiet else None)
        adapter.rebase(np.array(rows).reshape(-1, self.n), keep)
        return True

    def _covered(self, g: np.ndarray | None) -> np.ndarray:
        """State dimensions whose every noticeably acting action axis is identified."""
        if g is None:
            return np.zeros(self.n, dtype=bool)
        acts = (np.abs(g) * self.a_bar[None, :]) > self.e_sdot[:, None]     # (n, m)
        return ~(acts & ~self._identified[None, :]).any(axis=1)

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        """What ``info["safety"]["identification"]`` holds (see
        :class:`~ssp_gym.wrappers.stats.SafetyInfo`)."""
        if self._report is not None and not (self.running or self.active):
            # nothing has changed since the episode started
            return _fresh(self._report, self._report_arrays)
        rls = self.rls
        pole = rls.pole
        with np.errstate(divide="ignore"):
            tau = np.where(pole > 0, -self.dt / np.log(np.maximum(pole, 1e-300)), 0.0)
        obs = self.observer
        report = {
            "running": self.running,
            "corrected": self.active,
            "delay": int(self.correction.delay),
            "delay_estimate": int(self.delay_estimator.delay),
            "delay_evidence": float(self.delay_estimator.evidence),
            "gain": rls.gain,
            "gain_std": rls.gain_std,
            "gain_identified": rls.gain_identified(),
            "gain_differs": rls.differs(),
            "excited_steps": rls.excited,
            "lag_pole": pole,
            "lag_pole_std": rls.pole_std,
            "lag_time_constant": tau,
            "gain_max": float(self.correction.gain_max),
            "observer": obs.engaged,
            "noise_std": obs.noise_std if obs.engaged else self.noise.noise_std,
            "observer_estimate": obs.estimate if obs.engaged else None,
            "observer_e_s": obs.e_s if obs.engaged else None,
        }
        self._report = report
        self._report_arrays = tuple(k for k, v in report.items() if isinstance(v, np.ndarray))
        return _fresh(report, self._report_arrays)


def _fresh(report: dict[str, Any], arrays: tuple[str, ...] | None = None) -> dict[str, Any]:
    """A copy of ``report`` that shares no array with it (each step's info is its own);
    ``arrays``: the keys whose values are arrays, where known (the others are copied as
    they are)."""
    if arrays is None:
        arrays = tuple(k for k, v in report.items() if isinstance(v, np.ndarray))
    out = dict(report)
    for key in arrays:
        out[key] = out[key].copy()
    return out
