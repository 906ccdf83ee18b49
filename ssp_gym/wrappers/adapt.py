"""Bound adaptation: grow the model-error bounds when the real transitions leave them.

The robust CBF rows hold for model errors within the calibrated bounds ``e_sdot``, ``e_s``
(:mod:`ssp_gym.dynamics.uncertainty`). When the world differs from what the model was fitted on
(a faster or slower actuator, a delayed action, a different servo), the errors grow and the
guarantee's assumption fails. :class:`BoundAdapter` checks that assumption on every step: from
the measured transition ``(s_t, a_t, s_{t+1})`` and the model evaluated at ``s_t`` (the filter
has ``f``, ``g`` already) it computes the observed derivative residual, per dimension,

    ``r_t = |(s_{t+1} - s_t) / dt - (f(s_t) + g(s_t) a_t)|``   (forward difference, as calibrated)

and keeps the last :data:`WINDOW` of them. In every dimension where a residual of the window
exceeds the calibrated bound, the bounds the next QP uses are

    ``e_sdot = max(e_sdot_cal, INFLATION * max_window r)``,
    ``e_s = max(e_s_cal, dt * e_sdot)``

(``dt r`` is the residual of one held step; the factor covers the growth from one step to the
next); elsewhere they stay calibrated. They are the calibrated bounds while the residuals stay
inside them, grow on the step after one does not, and decay back once the window has passed
without excess. Every episode
starts from the calibrated bounds (:meth:`BoundAdapter.reset`), so an episode depends only on
its seed. The adaptation
reacts one step late: a fault is detected on the step that shows it, and the robust margin it
adds protects the steps after (the guard band covers the step itself for moderate faults).

**Quiet steps keep the evidence of a known mismatch.** In an episode started from a prior (a
plant the model is known not to fit: :func:`mismatch_prior`), while the bounds are inflated, a
step whose commanded control term is below the gain floor on every axis
(:data:`GAIN_MIN_CONTROL` calibrated bounds) and whose residual is inside the calibrated bounds
does not enter the window: a tool the filter holds still shows nothing about how far the plant
moves per command, so such steps must not age out the residuals that did. Without this, a
filter that brakes to a standstill for :data:`WINDOW` steps forgets the faster plant and lets
the next full-speed command through on the calibrated bounds. Without a known mismatch, quiet
steps age the window out as any other: keeping the evidence there too stops the scripted
expert far more often under an undeclared action gain (the bounds stay grown through its slow
final approach), and no collision under such faults calls for it.

**Actuator gain.** An additive bound grown on one axis says nothing about the others, but a
stronger actuator (the plant applies ``k g a``, ``k > 1``) errs on every axis in proportion to
the command, and it hides on an axis commanded at full speed, where the env clips ``k a`` back
to the box: the model's prediction is then right, the residual zero, and the first smaller
(braking) command on that axis moves ``k`` times what the QP planned. So the residual is also
read as a gain: on each dimension ``i`` whose residual exceeds the calibrated bound *along* the
model's control term ``c = g(s_t) a_t`` (the plant moved further in the commanded direction
than predicted) with ``|c_i| >= GAIN_MIN_CONTROL * e_sdot_cal_i``, the largest gain consistent
with the transition under the calibrated additive error is

    ``k_i = 1 + (sign(c_i) (sdot_obs - f - c)_i + e_sdot_cal_i) / |c_i|``,

and the next QPs assume a common gain in ``[1, k_max]``, ``k_max = min(max_gain, max over the
window and dimensions of k_i)`` (:func:`ssp_gym.safety.cbf.gain_robust_h`), on every axis.
Assumption: the gain is common to the filtered action entries and constant over the window, and
some step before the tool needs to brake shows it on an unsaturated axis; a gain that has never
been visible (every axis saturated until the first braking step) is covered only by the guard
band, up to ``k <= 1 + margin / (planned step towards the zone)``. While no residual exceeds
the calibrated bounds ``k_max = 1``: the nominal filter is unchanged.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BoundAdapter", "GAIN_MIN_CONTROL", "INFLATION", "MAX_GAIN", "WINDOW",
           "mismatch_prior"]

#: How many recent steps the observed residuals are taken over (2 s at the PSM's 0.1 s).
WINDOW = 20
#: Factor on the observed residuals before they become bounds.
INFLATION = 1.5
#: A dimension's transition is read as a gain only when its commanded control term is at least
#: this many calibrated bounds (below, the additive error dominates and the ratio means little).
GAIN_MIN_CONTROL = 2.0
#: The largest actuator gain the filter assumes from observed residuals (a bigger estimate is
#: cut here: the additive bounds grown from the same residuals still hold the rest).
MAX_GAIN = 2.0


class BoundAdapter:
    """Windowed residual monitor inside a safety filter (module docstring).

    Args:
        e_sdot, e_s: the calibrated bounds ``(n,)`` (``None``: zero).
        dt: the control period (seconds).
        n_state: the model's state dimension.
        difference: ``(x, y) -> x - y`` on states (wraps angles); default plain subtraction.
        window, inflation, max_gain: see :data:`WINDOW`, :data:`INFLATION`,
            :data:`MAX_GAIN`.

    Attributes after each step: ``e_sdot``, ``e_s`` (the bounds for the next QP), ``gain``
    (``k_max``, module docstring; ``1.0`` when no gain was seen), ``inflated``.
    """

    def __init__(self, e_sdot: np.ndarray | None, e_s: np.ndarray | None, dt: float,
                 n_state: int, difference=None, window: int = WINDOW,
                 inflation: float = INFLATION, max_gain: float = MAX_GAIN) -> None:
        if not dt > 0:
            raise ValueError(f"bound adaptation needs a positive control period, got dt={dt}")
        if window < 1 or not inflation >= 1.0:
            raise ValueError(f"window must be >= 1 and inflation >= 1, got {window}, {inflation}")
        if not (np.isfinite(max_gain) and max_gain >= 1.0):
            raise ValueError(f"max_gain must be a finite number >= 1, got {max_gain!r}")
        self.max_gain = float(max_gain)
        self.n = int(n_state)
        self.cal_sdot = np.zeros(self.n) if e_sdot is None else np.asarray(e_sdot, np.float64)
        self.cal_s = np.zeros(self.n) if e_s is None else np.asarray(e_s, np.float64)
        self.dt = float(dt)
        self._inv_dt = 1.0 / self.dt
        self.inflation = float(inflation)
        self.difference = difference
        self._window = np.zeros((int(window), self.n))
        self._gains = np.ones(int(window))  # the gain each step of the window showed
        self._gain_floor = GAIN_MIN_CONTROL * self.cal_sdot
        #: Steps whose residual exceeded the calibrated ``e_sdot`` in some dimension (ever).
        self.exceedances = 0
        self.reset()

    def reset(self, prior: np.ndarray | None = None) -> None:
        """Start an episode (so that it depends only on its seed, as Gymnasium's
        ``reset(seed=...)`` promises): from the calibrated bounds, or, with ``prior`` ``(n,)``,
        as if every step of the window had shown that residual. A filter whose model is known
        not to fit the plant starts so (:func:`mismatch_prior`): its first steps must not rely
        on bounds the plant is known to break, and measured residuals replace the prior one
        step at a time; quiet steps then keep the window's evidence (module doc)."""
        #: Whether quiet steps are kept out of the window: in an episode started from a prior.
        self.keep_quiet = prior is not None
        self._window[:] = 0.0 if prior is None else np.asarray(prior, dtype=np.float64)
        self._gains[:] = 1.0
        self._k = 0
        self.e_sdot = self.cal_sdot
        self.e_s = self.cal_s
        self.gain = 1.0
        #: Whether the current bounds are above the calibrated ones.
        self.inflated = False
        if prior is not None:
            self._apply(self._window.max(axis=0))

    def observe(self, s0: np.ndarray, sdot_model: np.ndarray, s1: np.ndarray,
                control: np.ndarray | None = None) -> bool:
        """Record one transition (``sdot_model = f(s0) + g(s0) a0``; arrays ``(n,)`` or
        ``(N, n)`` for a batch, whose worst residual per dimension is kept). ``control``: the
        model's control term ``g(s0) a0`` of the same shape, to read the residual as an
        actuator gain too (module docstring). Returns whether the bounds changed."""
        signed = self.difference(s1, s0) if self.difference is not None else s1 - s0
        signed *= self._inv_dt  # a new array: in place
        signed -= sdot_model
        return self.observe_residual(signed, control)

    def observe_residual(self, signed: np.ndarray, control: np.ndarray | None = None) -> bool:
        """Record one signed derivative residual ``(n,)`` (or ``(N, n)``), ``observed -
        predicted``, computed elsewhere (e.g. a state observer's evidence of a model error,
        :meth:`ssp_gym.wrappers.observer.KalmanObserver.excess`); otherwise as
        :meth:`observe`. Returns whether the bounds changed."""
        r_all = np.abs(signed)
        r = r_all.max(axis=0) if r_all.ndim == 2 else r_all
        if (self.keep_quiet and self.inflated and control is not None
                and not (r > self.cal_sdot).any()
                and (np.abs(control) < self._gain_floor).all()):
            return False  # a quiet step (see the module doc) keeps the window's evidence
        window = self._window
        k = self._k
        window[k] = r
        self._gains[k] = 1.0
        self._k = (k + 1) % window.shape[0]
        if (r > self.cal_sdot).any():
            self.exceedances += 1
            if control is not None:
                self._gains[k] = self._gain_seen(signed, r_all, control)
        elif not self.inflated:
            return False  # nothing in the window exceeds the calibrated bound
        self._apply(window.max(axis=0))
        return True

    def rebase(self, residuals: np.ndarray, keep: np.ndarray | None = None) -> None:
        """Replace the window's evidence by ``residuals`` ``(k, n)`` (absolute, most recent
        last): the same recent steps re-evaluated under a corrected model
        (:mod:`ssp_gym.wrappers.online`). Dimensions in ``keep`` ``(n,)`` keep the larger of
        their old window (e.g. a mismatch prior the correction does not yet cover) and the
        new residuals. The gains read from the old residuals are dropped. Updates the bounds."""
        old = self._window.copy()
        window = self._window
        window[:] = 0.0
        rows = np.asarray(residuals, dtype=np.float64).reshape(-1, self.n)[-window.shape[0]:]
        k = rows.shape[0]
        if k:
            window[-k:] = rows
        if keep is not None and np.any(keep):
            window[:, keep] = np.maximum(old[:, keep], window[:, keep])
        self._gains[:] = 1.0
        self._k = 0
        self._apply(window.max(axis=0))

    def _gain_seen(self, signed: np.ndarray, r: np.ndarray, control: np.ndarray) -> float:
        """The largest common gain one transition (or batch) is consistent with (module
        docstring), ``1.0`` where it shows none."""
        along = signed * np.sign(control)  # > 0: further than predicted in the commanded way
        mag = np.abs(control)
        shows = (r > self.cal_sdot) & (along > 0.0) & (mag >= self._gain_floor) & (mag > 0.0)
        if not shows.any():
            return 1.0
        ratio = (along[shows] + np.broadcast_to(self.cal_sdot, mag.shape)[shows]) / mag[shows]
        return float(min(self.max_gain, 1.0 + ratio.max()))

    def _apply(self, peak: np.ndarray) -> None:
        over = peak > self.cal_sdot  # the dimensions whose bound a recent residual exceeded
        self.gain = float(self._gains.max())
        if not over.any():
            self.e_sdot, self.e_s, self.inflated = self.cal_sdot, self.cal_s, False
            return
        grown = np.where(over, np.maximum(self.cal_sdot, self.inflation * peak), self.cal_sdot)
        self.e_sdot = grown
        self.e_s = np.where(over, np.maximum(self.cal_s, self.dt * grown), self.cal_s)
        self.inflated = True


def mismatch_prior(model: object, s: np.ndarray, action_bound: np.ndarray) -> np.ndarray:
    """The derivative error to assume before anything is measured on a plant the model is known
    not to fit: the model's own speed bound ``|f(s)| + |g(s)| a_bar`` per dimension (a plant
    moving up to twice as fast, or not at all, is within it)."""
    f, g = model.fg(s)
    return np.abs(f) + np.abs(g) @ action_bound
