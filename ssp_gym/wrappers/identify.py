"""Online identification of the actuator: action delay, per-axis gain and first-order lag.

A safety filter's model says how the state moves under the action it applies, ``sdot = f(s) +
g(s) a``. A real actuator may apply that action late, stronger or weaker, or smoothed. The
model class identified here, per control step ``t`` of period ``dt``, is

    ``s_{t+1} = s_t + dt (f(s_t) + g(s_t) u_t) + dt eps_t``,
    ``u_t = pole * u_{t-1} + (1 - pole) * sat(gain * a_{t-delay})``      (per action axis)

with ``a`` the filter's applied actions, ``delay`` in ``0 .. MAX_DELAY`` control steps, per
axis a ``gain`` and a discrete first-order lag ``pole`` (``pole = exp(-dt / tau)`` for a servo
time constant ``tau``; ``0``: no lag), ``sat`` the clip to the action box (an actuator whose
command saturates where the env clips it) and ``eps`` the model error the calibrated bound
``e_sdot`` covers. The model itself is ``delay = 0``, ``gain = 1``, ``pole = 0``.

**The effective command.** From one measured transition the command the plant applied is read
by weighted least squares, ``u_hat = argmin_u ||(y - g u) / e_sdot||^2`` with ``y = (s_{t+1} -
s_t) / dt - f(s_t)`` (:func:`effective_command`): its covariance ``(g^T W g)^-1`` (``W =
diag(e_sdot)^-2``) is the scale every test below is written in, so a model error at its
calibrated bound reads as one standard deviation. Transitions the plant clipped in a way the
model class does not describe (a target beyond the workspace walls) are left out.

**Delay** (:class:`DelayEstimator`). For each candidate ``k = 0 .. MAX_DELAY`` the recent
window of effective commands is fitted, per axis, by ``u_t = pole u_{t-1} + beta a_{t-k}``
(least squares with ``pole`` in ``[0, POLE_MAX]`` and ``beta / (1 - pole)`` in ``[MIN_GAIN,
MAX_GAIN]``), and the weighted residual sum ``SSR_k`` compared: which lag of the filter's own
actions explains the motion. The delay moves from the current ``d`` to the best ``k`` only when
``SSR_k <= SSR_d / DELAY_RATIO`` *and* ``(SSR_d - SSR_k) / s2 >= DELAY_EVIDENCE`` (a Gaussian
log-likelihood ratio of ``DELAY_EVIDENCE / 2``, with ``s2 >= 1`` the residual scale the best
fit leaves, so that measurement noise, which inflates every lag's residual alike, dilutes the
evidence instead of flipping the decision), with at least ``MIN_DELAY_DOF`` residual degrees
of freedom (under noise alone the ratio of two lags' sums is F-distributed; with 12 and more
degrees of freedom a ratio of 4 has a probability below 1 %), on ``DELAY_CONFIRM`` consecutive
steps. Constant commands explain every lag equally and so never move it. A clipped command
can look like a delay (a stronger actuator that saturates while the command slows down
follows the earlier, larger command), so the new lag must also fit no worse than the current
one on the samples that cannot be saturated (see below); the saturated ones, the onset of a
full command among them, still carry the evidence that separates a delay from a gain.

**Gain and lag** (:class:`ActuatorRLS`). Per axis, recursive least squares with forgetting
``FORGETTING`` on ``u_t = pole u_{t-1} + beta a_{t-delay}`` (``gain = beta / (1 - pole)``, the
steady-state gain), from a prior ``pole ~ 0 +- POLE_PRIOR_STD``, ``beta ~ 1 +- GAIN_PRIOR_STD``
(the model). An axis is updated only on a step that **excites** it: a command whose effect is
at least ``EXCITE_SNR`` standard deviations of the effective-command estimate, a valid
transition (and a valid previous one, whose effective command is the lag's regressor), and not
possibly **saturated**: ``|a| * gain_hi > a_bar`` (``gain_hi`` the upper confidence bound of the
gain, ``MAX_GAIN`` before any) *and* the measured command within ``Z_CONF`` standard deviations
of what a saturated plant would do (``pole u_{t-1} + (1 - pole) a_bar sign(a)``). So a
command the env clipped back into the box (the gain hides there) never counts, while a plant
that moves further than the box allows (a larger step size) or less (a slower servo) does. The
parameter covariance is the RLS matrix times the residual scale ``s2 = max(1, mean(nu^2 /
S))`` (the forgetting-weighted mean of the predictive errors ``nu``, each new sample against
the estimate before it, over their predictive variance ``S``): noise or unmodelled motion
widens the confidence from the second sample on instead of faking it. Where that scale exceeds
the calibrated one it is an estimate from few samples, so the tests below then use the Student-t
quantile of its degrees of freedom (:data:`T_QUANTILES`) instead of ``Z_CONF``.

**What counts as identified**, per axis: at least ``MIN_EXCITED`` excited steps and a gain
standard deviation (at the multiplier's confidence) at most ``GAIN_STD_MAX`` or, where coarser,
the axis' resolution (the deviation of one transition's effective command at full command: a
gain error below it moves the tool by less than the calibrated model error; with a lag, the
deviation of the one-step response ``(1 - pole) gain``); the lag: ``LAG_MIN_EXCITED`` excited
steps, a pole deviation at most ``POLE_STD_MAX`` and a residual scale ``LAG_EVIDENCE`` times
below the gain model's. It **differs** from the model when ``|gain - 1| > z std + GAIN_TOL``
or, for an identified pole, ``pole > z std + POLE_TOL`` (``z``: ``Z_CONF`` or the Student-t
quantile above): the correction built from it (:mod:`ssp_gym.wrappers.correction`) engages
only then, so a plant the model fits leaves the filter exactly as it was.

Guarantees, under the model class above with ``eps`` within the calibrated bounds and
measurement noise within the calibrated ``e_s``: a delay is announced only on a likelihood
ratio of ``exp(DELAY_EVIDENCE / 2)`` over the current one; gain and pole estimates are the
RLS's, with the stated standard deviations as Gaussian approximations. Measurement noise beyond
``e_s`` biases the pole's regressor (errors in variables), so under detected noise the pole is
held at the model's (``fix_pole``) and only the gains are identified.
"""

from __future__ import annotations

import numpy as np

from ssp_gym.wrappers.small_arrays import RowWindow, all_true, any_true, pinv_symmetric

__all__ = [
    "ActuatorRLS",
    "DelayEstimator",
    "DELAY_EVIDENCE",
    "DELAY_RATIO",
    "DELAY_WINDOW",
    "EXCITE_SNR",
    "GAIN_STD_MAX",
    "GAIN_TOL",
    "LAG_EVIDENCE",
    "MAX_DELAY",
    "MAX_GAIN",
    "MIN_EXCITED",
    "MIN_GAIN",
    "OTHER_LAGS",
    "POLE_MAX",
    "POLE_STD_MAX",
    "POLE_TOL",
    "Z_CONF",
    "effective_command",
]

#: An action axis that keeps less than this share of its information (``g^T W g`` diagonal)
#: on a transition's valid state dimensions is unobserved in that transition.
OBSERVED_SHARE = 0.5
#: The largest action delay considered (control steps).
MAX_DELAY = 3
#: Transitions the delay is judged over.
DELAY_WINDOW = 10
#: Fewest valid transitions in the window before the delay may change, and fewest residual
#: degrees of freedom of the fits (weighted samples less two parameters per axis): with few,
#: the residual sums of two lags differ by large factors by chance.
MIN_DELAY_STEPS = 3
MIN_DELAY_DOF = 12
#: Consecutive updates a new delay must win before it is taken.
DELAY_CONFIRM = 2
#: A new delay needs ``(SSR_current - SSR_new) / s2`` at least this (likelihood ratio
#: ``exp(DELAY_EVIDENCE / 2)``, about 5 standard deviations).
DELAY_EVIDENCE = 25.0
#: ... and a residual sum at most ``1 / DELAY_RATIO`` of the current delay's.
DELAY_RATIO = 4.0
#: A command excites its axis when its effect is at least this many standard deviations of
#: the effective-command estimate.
EXCITE_SNR = 1.0
#: Confidence multiplier (standard deviations) of the "differs" and "saturated" tests.
Z_CONF = 3.0
#: Student-t quantiles at the one-sided level of ``Z_CONF`` (``Phi(3) = 0.99865``) for 1, 2,
#: ... 10, 15, 20, 30 degrees of freedom: the multiplier where the residual scale had to be
#: estimated (it exceeds the calibrated one) from few samples.
T_QUANTILES = ((1, 235.8), (2, 19.21), (3, 9.22), (4, 6.62), (5, 5.51), (6, 4.90), (7, 4.53),
               (8, 4.28), (9, 4.09), (10, 3.96), (15, 3.59), (20, 3.42), (30, 3.27))
#: A gain differs from the model's 1 only beyond this (on top of ``Z_CONF`` deviations).
GAIN_TOL = 0.05
#: A pole differs from the model's 0 only beyond this.
POLE_TOL = 0.1
#: Excited steps before an axis' gain can count as identified, and before its lag can (the lag
#: model has two parameters: a few noisy samples fit it by chance).
MIN_EXCITED = 4
LAG_MIN_EXCITED = 6
#: Largest gain / pole standard deviation of an identified axis.
GAIN_STD_MAX = 0.05
POLE_STD_MAX = 0.1
#: The lag model is used only where its residual scale is this many times below the gain
#: model's.
LAG_EVIDENCE = 4.0
#: RLS forgetting factor per excited step (a memory of about 20 excited steps).
FORGETTING = 0.95
#: Prior standard deviations around the model (``beta = 1``, ``pole = 0``).
GAIN_PRIOR_STD = 1.0
POLE_PRIOR_STD = 0.3
#: The range of gains and poles the fits may return.
MAX_GAIN = 2.0
MIN_GAIN = 0.2
POLE_MAX = 0.95


def effective_command(y: np.ndarray, g: np.ndarray, sigma_y: np.ndarray,
                      valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The command ``u`` ``(m,)`` that best explains the control part ``y`` ``(n,)`` of a
    measured derivative (``y = sdot - f``) through ``g`` ``(n, m)``, weighted by the error
    scale ``sigma_y`` ``(n,)``, and its standard deviations (module docstring). ``valid``
    ``(n,)``: the state dimensions to use (default all); an action axis that keeps less than
    ``OBSERVED_SHARE`` of its information on them is unobserved (``u = 0``, deviation
    ``inf``), and the others are solved for alone.

    >>> import numpy as np
    >>> u, sd = effective_command(np.array([2.0, 0.5]), np.eye(2), np.array([0.1, 0.1]))
    >>> u.tolist(), sd.tolist()
    ([2.0, 0.5], [0.1, 0.1])
    """
    gw = g / sigma_y[:, None]
    full = np.einsum("ij,ij->j", gw, gw)
    # an all-valid mask multiplies by one: the same numbers without it (the common case)
    masked = valid is not None and not all_true(valid)
    if masked:
        gw = gw * valid[:, None]
        strength = np.einsum("ij,ij->j", gw, gw)
    else:
        strength = full
    has = (strength > 0.0) & (strength >= OBSERVED_SHARE * full)
    u = np.zeros(g.shape[1])
    sd = np.empty(g.shape[1])
    sd.fill(np.inf)
    if any_true(has):
        a = gw[:, has]
        cov = pinv_symmetric(a.T @ a)
        yw = y / sigma_y
        if masked:
            yw = yw * valid
        u[has] = cov @ (a.T @ yw)
        var = cov.diagonal()
        positive = var > 0.0
        sd[has] = np.where(positive, np.sqrt(np.where(positive, var, 1.0)), np.inf)
    return u, sd


def saturation_suspect(a: np.ndarray, u: np.ndarray, u_prev: np.ndarray, sd: np.ndarray,
                       a_bar: np.ndarray, gain_hi: np.ndarray,
                       pole: np.ndarray) -> np.ndarray:
    """Where a command ``a`` may have been clipped by the plant (module docstring): ``|a|
    gain_hi > a_bar`` and the measured command ``u`` within ``Z_CONF sd`` of the saturated
    response ``pole u_prev + (1 - pole) a_bar sign(a)``. Shapes broadcast."""
    may = np.abs(a) * gain_hi > a_bar
    saturated = pole * u_prev + (1.0 - pole) * a_bar * np.sign(a)
    return may & (np.abs(u - saturated) <= Z_CONF * sd)


#: Per lag, the indices of the other lags (the evidence compares it with the best of them).
OTHER_LAGS = tuple(np.array([k for k in range(MAX_DELAY + 1) if k != d])
                    for d in range(MAX_DELAY + 1))


class DelayEstimator:
    """Which lag of the applied actions explains the measured motion (module docstring).

    Args:
        m: action size; a_bar: the action box's half-width per axis ``(m,)``.
        fixed: a delay to keep (no estimation), or ``None`` (estimate from 0).
        window: transitions the evidence is taken over.

    After each :meth:`update`: ``delay``, ``evidence`` (``(SSR_other - SSR_delay) / s2`` for
    the best other lag: how much better the current delay explains the window; ``0`` before
    the window holds enough) and ``ssr`` ``(MAX_DELAY + 1,)`` (the normalised residual sums).
    """

    def __init__(self, m: int, a_bar: np.ndarray, fixed: int | None = None,
                 window: int = DELAY_WINDOW) -> None:
        self.m = int(m)
        self.a_bar = np.asarray(a_bar, dtype=np.float64)
        self.fixed = fixed
        k = MAX_DELAY + 1
        # per row: u, u_prev, the candidates a_t, a_{t-1}, ..., the weights 1 / sd^2 (0:
        # unusable) and the weights with 0 where possibly saturated
        self._rows = RowWindow(window, (self.m,), (self.m,), (k, self.m), (self.m,), (self.m,))
        self.reset()

    def reset(self) -> None:
        """Start an episode (the delay goes back to the fixed one, or 0)."""
        self._rows.clear()
        self.delay = 0 if self.fixed is None else int(self.fixed)
        self.evidence = 0.0
        self._streak = (None, 0)  # the lag that won the last tests, and how many in a row
        self.ssr = np.zeros(MAX_DELAY + 1)

    def update(self, u: np.ndarray, sd: np.ndarray, u_prev: np.ndarray,
               candidates: np.ndarray, gain_hi: np.ndarray, pole: np.ndarray) -> bool:
        """Add one valid transition: its effective command ``u`` with deviations ``sd``, the
        previous step's ``u_prev`` (``0`` at the start of an episode), ``candidates``
        ``(MAX_DELAY + 1, m)`` (the applied actions ``a_t, a_{t-1}, ...``) and the current gain
        upper bounds and poles (for the saturation test). Returns whether the delay changed."""
        candidates = np.asarray(candidates, dtype=np.float64)
        sat = saturation_suspect(candidates, u, u_prev, sd, self.a_bar, gain_hi, pole).any(0)
        use = np.isfinite(sd) & (sd > 0.0)
        w = np.where(use, 1.0 / np.where(use, sd, 1.0) ** 2, 0.0)
        rows = self._rows
        rows.push(u, u_prev, candidates, w, np.where(sat, 0.0, w))
        if self.fixed is not None or len(rows) < MIN_DELAY_STEPS:
            return False
        e, ep, c, wt, _ = rows.arrays()                    # (N, m), (N, m), (N, K, m), (N, m)
        ssr, dof = self._fit(e, ep, c, wt)
        self.ssr = ssr
        best = int(np.argmin(ssr))
        s2 = max(1.0, float(ssr[best]) / max(dof, 1.0))
        cur = self.delay
        self.evidence = float((ssr[OTHER_LAGS[cur]].min() - ssr[cur]) / s2)
        wins = (best != cur and dof >= MIN_DELAY_DOF and ssr[best] * DELAY_RATIO <= ssr[cur]
                and (ssr[cur] - ssr[best]) / s2 >= DELAY_EVIDENCE)
        if wins:  # and not worse on the samples that cannot be saturated (module docstring)
            unsat, _ = self._fit(e, ep, c, rows.arrays()[4])
            wins = bool(unsat[best] <= unsat[cur])
        if not wins:
            self._streak = (None, 0)
            return False
        lag, count = self._streak
        count = count + 1 if lag == best else 1
        self._streak = (best, count)
        if count < DELAY_CONFIRM:
            return False
        self.delay = best
        self._streak = (None, 0)
        self.evidence = float((ssr[OTHER_LAGS[best]].min() - ssr[best]) / s2)
        return True

    @staticmethod
    def _fit(e: np.ndarray, ep: np.ndarray, c: np.ndarray,
             w: np.ndarray) -> tuple[np.ndarray, float]:
        """Per lag, the summed weighted residual of the per-axis fits ``e = pole ep + beta c_k``
        (module docstring) and the residual degrees of freedom."""
        ck = c.transpose(1, 0, 2)                          # (K, N, m)
        wep = w * ep                                        # products shared by the sums
        wck = w * ck
        a11 = (wep * ep).sum(0)                             # (m,)
        b1 = (wep * e).sum(0)
        yy = (w * e * e).sum(0)
        a12 = (wep * ck).sum(1)                             # (K, m)
        a22 = (wck * ck).sum(1)
        b2 = (wck * e).sum(1)
        # the constrained least squares of a convex quadratic: the unconstrained optimum where
        # it is feasible, else the best point of the edges pole = 0 and pole = POLE_MAX
        det = a11 * a22 - a12 * a12
        ok = det > 1e-9 * a11 * a22
        safe = np.where(ok, det, 1.0)
        pole_u = (a22 * b1 - a12 * b2) / safe
        beta_u = (a11 * b2 - a12 * b1) / safe
        gain_u = beta_u / np.where(pole_u < 1.0, 1.0 - pole_u, 1.0)
        feasible = (ok & (pole_u >= 0.0) & (pole_u <= POLE_MAX) & (gain_u >= MIN_GAIN)
                    & (gain_u <= MAX_GAIN))
        # the three candidates (the optimum, the edges pole = 0 and pole = POLE_MAX) stacked
        # on a leading axis, each evaluated elementwise as on its own: one pass for all three
        pole = np.empty((3,) + a22.shape)
        pole[0] = pole_u
        pole[1] = 0.0
        pole[2] = POLE_MAX
        beta = np.empty_like(pole)
        beta[0] = beta_u
        edges = pole[1:]
        # on the edges the best beta at the fixed pole (a convex 1-D problem: clip)
        curved = a22 > 0.0
        best = np.where(curved, (b2 - edges * a12) / np.where(curved, a22, 1.0), 0.0)
        beta[1:] = np.clip(best, (1.0 - edges) * MIN_GAIN, (1.0 - edges) * MAX_GAIN)
        candidates = (yy - 2.0 * pole * b1 - 2.0 * beta * b2 + pole * pole * a11
                      + 2.0 * pole * beta * a12 + beta * beta * a22)
        candidates[0] = np.where(feasible, candidates[0], np.inf)
        ssr = candidates.min(axis=0)
        used = float(np.count_nonzero(w > 0))
        return np.maximum(ssr, 0.0).sum(1), used - 2.0 * e.shape[1]


def t_quantile(dof: np.ndarray) -> np.ndarray:
    """The Student-t quantile of :data:`T_QUANTILES` for ``dof`` degrees of freedom (linear in
    ``1 / dof`` between the tabulated ones, ``Z_CONF`` in the limit).

    >>> float(t_quantile(np.array(4.0))), float(round(t_quantile(np.array(1e9)), 3))
    (6.62, 3.0)
    """
    key = (T_QUANTILES, Z_CONF)
    if _T_TABLE[0] != key:  # built once (the table is constant; rebuilt if it is replaced)
        table = np.array(T_QUANTILES + ((np.inf, Z_CONF),))
        inv = 1.0 / table[:, 0]
        _T_TABLE[:] = [key, inv[::-1], table[::-1, 1]]
    return np.interp(1.0 / np.maximum(dof, 1.0), _T_TABLE[1], _T_TABLE[2])


#: :func:`t_quantile`'s table as it interpolates it: ``[(T_QUANTILES, Z_CONF), 1 / dof
#: ascending, the quantiles]``.
_T_TABLE: list = [None, None, None]


def _multiplier(s2: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Per axis ``Z_CONF`` where the residual scale ``s2`` is the calibrated one, else the
    Student-t quantile of ``count`` (at least 1) samples (:func:`t_quantile`, evaluated only
    when some axis needs it)."""
    above = s2 > 1.0
    if not any_true(above):
        return np.full(s2.shape, Z_CONF)
    return np.where(above, t_quantile(count), Z_CONF)


class ActuatorRLS:
    """Per-axis recursive least squares for the gain and the first-order lag (module
    docstring): two models per axis, the gain alone (``u_t = gain a``) and the lag
    (``u_t = pole u_{t-1} + beta a``); the lag is used only where it explains the motion at
    least ``LAG_EVIDENCE`` times better (residual scale) and its pole is identified.

    Args:
        m: action size; a_bar: the action box's half-width per axis ``(m,)``.
        forgetting: the forgetting factor per excited step.

    The estimates are kept in information form with the prior's information restored at the
    rate it is forgotten (``Lambda <- mu Lambda + (1 - mu) Lambda_0 + phi phi^T``): data in a
    direction the recent commands did not excite (alternating commands do not separate a lag
    from a gain) leaves the estimate at the prior there instead of drifting.

    Attributes: ``gain``, ``gain_std``, ``pole``, ``pole_std`` ``(m,)`` (the lag model's pole,
    reported whether or not it is used), ``excited`` ``(m,)`` (excited steps this episode),
    ``unclipped`` ``(m,)`` (the axis was seen to move beyond the action box: its plant does not
    clip there), ``scale2`` ``(m,)`` (the used model's residual scale), ``best_scale2`` (the better
    model's) and ``fix_pole`` (hold the lag out, set under measurement noise).
    """

    def __init__(self, m: int, a_bar: np.ndarray, forgetting: float = FORGETTING) -> None:
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.m = int(m)
        self.a_bar = np.asarray(a_bar, dtype=np.float64)
        self.mu = float(forgetting)
        self._i1 = 1.0 / GAIN_PRIOR_STD ** 2                         # gain model prior
        self._i2 = np.diag([1.0 / POLE_PRIOR_STD ** 2, 1.0 / GAIN_PRIOR_STD ** 2])
        self._v2 = self._i2 @ np.array([0.0, 1.0])
        self._fix_pole = False
        self._gain_std_max = np.full(self.m, GAIN_STD_MAX)
        self.reset()

    @property
    def gain_std_max(self) -> np.ndarray:
        """Per axis, the largest gain deviation of an identified axis: ``GAIN_STD_MAX``, or the
        axis' resolution where coarser (:meth:`set_resolution`)."""
        return self._gain_std_max

    @gain_std_max.setter
    def gain_std_max(self, value: np.ndarray) -> None:
        self._gain_std_max = np.asarray(value, dtype=np.float64)
        self._derive()

    def set_resolution(self, sd: np.ndarray) -> None:
        """The effective-command deviation ``(m,)`` of one transition at the calibrated error
        scale: a gain known to ``sd / a_bar`` moves the tool at full speed by less than the
        calibrated model error, so an axis whose deviation is below that also counts as
        identified (an axis the calibration found noisy needs no more)."""
        res = np.where(np.isfinite(sd), sd, 0.0) / self.a_bar
        self.gain_std_max = np.maximum(GAIN_STD_MAX, res)

    @property
    def fix_pole(self) -> bool:
        """Whether the lag is held out (the gain model alone is used)."""
        return self._fix_pole

    @fix_pole.setter
    def fix_pole(self, value: bool) -> None:
        self._fix_pole = bool(value)
        self._summarise()

    def reset(self) -> None:
        """Start from the prior (the model: ``pole = 0``, ``gain = 1``)."""
        m = self.m
        self._l1 = np.full(m, self._i1)
        self._h1 = np.full(m, self._i1)
        self._l2 = np.tile(self._i2, (m, 1, 1))
        self._h2 = np.tile(self._v2, (m, 1))
        self._ssr1 = np.zeros(m)
        self._ssr2 = np.zeros(m)
        self._n1 = np.zeros(m)      # forgetting-weighted counts of the residuals in _ssr1, _ssr2
        self._n2 = np.zeros(m)
        self.excited = np.zeros(m, dtype=int)
        self.unclipped = np.zeros(m, dtype=bool)
        self._summarise()

    def gain_hi(self) -> np.ndarray:
        """Upper confidence bound of each axis' gain (``MAX_GAIN`` until identified)."""
        return self._gain_hi.copy()

    def gain_identified(self) -> np.ndarray:
        """Axes with enough excitation and a small enough gain deviation (module docstring)."""
        return self._identified.copy()

    def pole_identified(self) -> np.ndarray:
        """Axes whose lag is identified and used (never while ``fix_pole``)."""
        return self.lagged.copy()

    def differs(self) -> np.ndarray:
        """Identified axes whose gain or lag differs from the model's (module docstring)."""
        return self._differs.copy()

    def pole_used(self) -> np.ndarray:
        """The pole a correction uses per axis: the estimate where the lag is used, else 0."""
        return self._pole_used.copy()

    def excites(self, a: np.ndarray, u: np.ndarray, u_prev: np.ndarray,
                sd: np.ndarray) -> np.ndarray:
        """Which axes the command ``a`` (the one in effect) excites on a valid transition with
        measured command ``u`` ``(m,)`` (module docstring)."""
        strong = np.abs(a) >= EXCITE_SNR * sd
        sat = saturation_suspect(a, u, u_prev, sd, self.a_bar, self._gain_hi, self._pole_used)
        return strong & ~sat & np.isfinite(sd)

    def update(self, a: np.ndarray, u: np.ndarray, u_prev: np.ndarray, sd: np.ndarray,
               mask: np.ndarray) -> None:
        """One step on the axes in ``mask`` (``a``: the command in effect, ``u``, ``sd``: the
        measured command and its deviations, ``u_prev``: the previous one)."""
        selected = mask.tolist()
        if not any(selected):
            return
        every = all(selected)  # then np.where(mask, new, old) is new: skipped
        mu, keep = self.mu, 1.0 - self.mu
        inv = 1.0 / np.where(mask, sd, 1.0)
        x, y, xp = a * inv, u * inv, u_prev * inv
        sel = mask
        # each model's residual scale is read from its *predictive* errors (the new sample
        # against the estimate before it, over its predictive variance): a-posteriori errors of
        # a few samples are near zero whatever the noise, predictive ones are not
        # the gain model
        l1p = mu * self._l1 + keep * self._i1
        h1p = mu * self._h1 + keep * self._i1
        r1 = (y - x * (h1p / l1p)) ** 2 / (1.0 + x * x / l1p)
        l1 = l1p + x * x
        h1 = h1p + x * y
        self._l1 = l1 if every else np.where(sel, l1, self._l1)
        self._h1 = h1 if every else np.where(sel, h1, self._h1)
        # a model's predictive errors count once it has seen as many samples as it has
        # parameters (before, they measure the prior, not the noise)
        seen = self.excited
        c1 = sel & (seen >= 1)
        self._ssr1 = np.where(c1, mu * self._ssr1 + r1, self._ssr1)
        self._n1 = np.where(c1, mu * self._n1 + 1.0, self._n1)
        # the lag model
        phi = np.empty((self.m, 2))                                      # (m, 2)
        phi[:, 0] = xp
        phi[:, 1] = x
        l2p = mu * self._l2 + keep * self._i2
        h2p = mu * self._h2 + keep * self._v2
        cov = np.linalg.inv(l2p)
        th = np.einsum("mij,mj->mi", cov, h2p)
        r2 = ((y - np.einsum("mi,mi->m", phi, th)) ** 2
              / (1.0 + np.einsum("mi,mij,mj->m", phi, cov, phi)))
        l2 = l2p + phi[:, :, None] * phi[:, None, :]
        h2 = h2p + phi * y[:, None]
        self._l2 = l2 if every else np.where(sel[:, None, None], l2, self._l2)
        self._h2 = h2 if every else np.where(sel[:, None], h2, self._h2)
        c2 = sel & (seen >= 2)
        self._ssr2 = np.where(c2, mu * self._ssr2 + r2, self._ssr2)
        self._n2 = np.where(c2, mu * self._n2 + 1.0, self._n2)
        self.excited = self.excited + sel
        self.unclipped |= sel & (np.abs(u) > self.a_bar + Z_CONF * sd)
        self._summarise()

    def _summarise(self) -> None:
        """The estimates, deviations and the used model per axis from the information form
        (class docstring). The lag model's gain, deviation and multiplier are computed only
        where some axis can use it (they are read only there)."""
        m = self.m
        # the gain model
        n1 = np.maximum(self._n1, 1.0)
        s2_1 = np.maximum(1.0, self._ssr1 / n1)
        gain1 = self._h1 / self._l1
        std1 = np.sqrt(s2_1 / self._l1)
        # the lag model: gain = beta / (1 - pole), by the delta method
        n2 = np.maximum(self._n2, 1.0)
        s2_2 = np.maximum(1.0, self._ssr2 / n2)
        cov = np.linalg.inv(self._l2) * s2_2[:, None, None]
        th = np.linalg.solve(self._l2, self._h2[:, :, None])[:, :, 0]
        pole = np.clip(th[:, 0], 0.0, POLE_MAX)
        pole_std = np.sqrt(np.maximum(cov[:, 0, 0], 0.0))
        # the confidence multiplier: Z_CONF at the calibrated scale, a Student-t quantile
        # where the scale had to be estimated from the samples (module docstring)
        z1 = _multiplier(s2_1, n1)
        may_lag = ((self.excited >= LAG_MIN_EXCITED) & (pole_std <= POLE_STD_MAX)
                   & (s2_1 >= LAG_EVIDENCE * s2_2))
        self.pole = pole
        self.pole_std = pole_std
        if self._fix_pole or not any_true(may_lag):  # the gain model on every axis
            self.lagged = np.zeros(m, dtype=bool)
            self.z = z1
            self.gain = np.clip(gain1, MIN_GAIN, MAX_GAIN)
            self.gain_std = std1
            self.scale2 = s2_1
        else:
            z2 = _multiplier(s2_2, n2)
            beta = th[:, 1]
            one = 1.0 - pole
            jac = np.empty((m, 2))
            jac[:, 0] = beta / one ** 2
            jac[:, 1] = 1.0 / one
            gain2 = beta / one
            std2 = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", jac, cov, jac), 0.0))
            self.lagged = may_lag & (pole > z2 * pole_std + POLE_TOL)
            self.z = np.where(self.lagged, z2, z1)
            self.gain = np.clip(np.where(self.lagged, gain2, gain1), MIN_GAIN, MAX_GAIN)
            self.gain_std = np.where(self.lagged, std2, std1)
            self.scale2 = np.where(self.lagged, s2_2, s2_1)
        #: the residual scale of the better of the two models (whether or not it is used)
        self.best_scale2 = np.minimum(s2_1, s2_2)
        self._derive()

    def _derive(self) -> None:
        """What :meth:`gain_identified`, :meth:`gain_hi`, :meth:`differs` and
        :meth:`pole_used` return, computed once per change of the estimates (they are read
        several times per step) instead of on every call."""
        # the deviation counted at the multiplier's confidence (a Student-t quantile where the
        # scale was estimated): an estimate from few noisy samples is not identified
        # with a lag the command acts on the step through (1 - pole) gain: an error of the
        # gain moves the tool within the step by (1 - pole) of it
        lagged = self.lagged
        lag = any_true(lagged)
        if lag:
            one_step = np.where(lagged, 1.0 - self.pole, 1.0)
            deviation = self.gain_std * one_step * (self.z / Z_CONF)
        else:  # a factor of one everywhere: the same numbers without it
            deviation = self.gain_std * (self.z / Z_CONF)
        identified = (self.excited >= MIN_EXCITED) & (deviation <= self._gain_std_max)
        self._identified = identified
        if any_true(identified):
            self._gain_hi = np.where(identified, self.gain + self.z * self.gain_std, MAX_GAIN)
            gain_off = np.abs(self.gain - 1.0) > self.z * self.gain_std + GAIN_TOL
            self._differs = identified & (gain_off | lagged)
        else:
            self._gain_hi = np.full(self.m, MAX_GAIN)
            self._differs = np.zeros(self.m, dtype=bool)
        self._pole_used = np.where(lagged, self.pole, 0.0) if lag else np.zeros(self.m)
