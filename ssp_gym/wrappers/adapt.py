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
"""

from __future__ import annotations

import numpy as np

__all__ = ["BoundAdapter", "INFLATION", "WINDOW", "mismatch_prior"]

#: How many recent steps the observed residuals are taken over (2 s at the PSM's 0.1 s).
WINDOW = 20
#: Factor on the observed residuals before they become bounds.
INFLATION = 1.5


class BoundAdapter:
    """Windowed residual monitor inside a safety filter (module docstring).

    Args:
        e_sdot, e_s: the calibrated bounds ``(n,)`` (``None``: zero).
        dt: the control period (seconds).
        n_state: the model's state dimension.
        difference: ``(x, y) -> x - y`` on states (wraps angles); default plain subtraction.
        window, inflation: see :data:`WINDOW`, :data:`INFLATION`.
    """

    def __init__(self, e_sdot: np.ndarray | None, e_s: np.ndarray | None, dt: float,
                 n_state: int, difference=None, window: int = WINDOW,
                 inflation: float = INFLATION) -> None:
        if not dt > 0:
            raise ValueError(f"bound adaptation needs a positive control period, got dt={dt}")
        if window < 1 or not inflation >= 1.0:
            raise ValueError(f"window must be >= 1 and inflation >= 1, got {window}, {inflation}")
        self.n = int(n_state)
        self.cal_sdot = np.zeros(self.n) if e_sdot is None else np.asarray(e_sdot, np.float64)
        self.cal_s = np.zeros(self.n) if e_s is None else np.asarray(e_s, np.float64)
        self.dt = float(dt)
        self._inv_dt = 1.0 / self.dt
        self.inflation = float(inflation)
        self.difference = difference
        self._window = np.zeros((int(window), self.n))
        #: Steps whose residual exceeded the calibrated ``e_sdot`` in some dimension (ever).
        self.exceedances = 0
        self.reset()

    def reset(self, prior: np.ndarray | None = None) -> None:
        """Start an episode (so that it depends only on its seed, as Gymnasium's
        ``reset(seed=...)`` promises): from the calibrated bounds, or, with ``prior`` ``(n,)``,
        as if every step of the window had shown that residual. A filter whose model is known
        not to fit the plant starts so (:func:`mismatch_prior`): its first steps must not rely
        on bounds the plant is known to break, and measured residuals replace the prior one
        step at a time."""
        self._window[:] = 0.0 if prior is None else np.asarray(prior, dtype=np.float64)
        self._k = 0
        self.e_sdot = self.cal_sdot
        self.e_s = self.cal_s
        #: Whether the current bounds are above the calibrated ones.
        self.inflated = False
        if prior is not None:
            self._apply(self._window.max(axis=0))

    def observe(self, s0: np.ndarray, sdot_model: np.ndarray, s1: np.ndarray) -> bool:
        """Record one transition (``sdot_model = f(s0) + g(s0) a0``; arrays ``(n,)`` or
        ``(N, n)`` for a batch, whose worst residual per dimension is kept). Returns whether the
        bounds changed."""
        diff = self.difference(s1, s0) if self.difference is not None else s1 - s0
        r = np.abs(diff * self._inv_dt - sdot_model)
        if r.ndim == 2:
            r = r.max(axis=0)
        window = self._window
        window[self._k] = r
        self._k = (self._k + 1) % window.shape[0]
        exceeded = r > self.cal_sdot
        if exceeded.any():
            self.exceedances += 1
        elif not self.inflated:
            return False  # nothing in the window exceeds the calibrated bound
        self._apply(window.max(axis=0))
        return True

    def _apply(self, peak: np.ndarray) -> None:
        over = peak > self.cal_sdot  # the dimensions whose bound a recent residual exceeded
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
