"""State estimation for a safety filter whose measured state is noisy.

The robust rows hold for every state in ``[s - e_s, s + e_s]`` around the state the QP is given
(:mod:`ssp_gym.safety.cbf`); the calibrated ``e_s`` is the model's one-step prediction error,
which is also all the measurement error it allows. A sensor noisier than that (instrument
tracking errs by about a millimetre) breaks the assumption, and read through finite differences
of positions it looks like a model error twenty times the calibrated one, so the bound
adaptation inflates until the filter only brakes. Measurement-robust CBFs (Dean et al. 2020;
Cosner et al. 2021) instead give the QP a state estimate and the radius its error lies in.

**Detection** (:class:`NoiseDetector`). Noise ``v_t`` on the measured state makes the model's
derivative residual ``r_t = (z_{t+1} - z_t) / dt - (f + g u)`` carry ``(v_{t+1} - v_t) / dt``:
large, and negatively correlated from one step to the next (lag-one correlation ``-1/2`` for
white noise), where a plant mismatch (a gain, an unmodelled delay under smooth commands) gives
residuals that follow the command and correlate positively. Over the last ``NOISE_WINDOW``
residuals (normalised by the calibrated ``e_sdot``) noise is **detected** when some dimension's
mean square exceeds ``NOISE_EXCESS`` *and* the pooled lag-one correlation is at most
``NOISE_CORRELATION``; its level is estimated as ``sigma_v^2 = mean((dt r)^2) / 2`` per dimension
(an upper estimate: it includes the model error). Without noise beyond the calibrated bounds it
never fires, so the filter is unchanged.

**Observer** (:class:`KalmanObserver`). A Kalman filter on the control-affine model and the
applied commands, with the model error split into a white part and a slowly wandering bias,

    ``x_{t+1} = x_t + dt (f(x_t) + g(x_t) u_t + beta_t) + w_t``,  ``beta_{t+1} = beta_t + w'_t``,
    ``z_t = x_t + v_t``,

``w ~ N(0, (WHITE_SHARE dt e_sdot)^2)``, ``w' ~ N(0, e_sdot^2 dt / BIAS_TIME)``, ``v ~ N(0, R)``
(``F`` linearised with the model's drift Jacobian). ``R`` is the declared ``obs_noise^2`` (a
standard deviation in metres; uniform noise of half-width ``w`` has ``w / sqrt(3)``, so giving
``w`` is conservative) or, undeclared, estimated by covariance matching on the innovations
(``E[nu nu] = P^- + R``, Mehra 1970) as an exponential average with factor ``NOISE_AVERAGING``,
never below the calibrated ``e_s^2 / 3``; a declared level is grown the same way when the
innovations show more. The QP gets the posterior mean and

    ``e_s = max(e_s_cal, Z_OBSERVER sqrt(diag P))``,

a per-dimension interval at level ``OBSERVER_LEVEL`` if the errors are Gaussian with covariance
``P`` (the linear model with the stated noises; uniform sensor noise averages towards Gaussian
in the filter). What it does not guarantee: coverage when the model error leaves ``e_sdot`` (the
bias state then absorbs it only at the rate ``BIAS_TIME`` allows), or for noise that is not
zero-mean.

**Model-error evidence from the innovations.** The bias estimate is the model's derivative error
read through the innovations, not through differences of noisy positions:
:meth:`KalmanObserver.excess` returns, per dimension where ``|beta| - Z_CONF sd(beta)``
exceeds the calibrated ``e_sdot`` (significant evidence of a model error beyond its bound),
``|beta| + Z_CONF sd(beta)`` with its sign, else 0: what the bound adaptation reads while the
observer runs.
"""

from __future__ import annotations

import numpy as np

from ssp_gym.wrappers.identify import Z_CONF
from ssp_gym.wrappers.small_arrays import RowWindow

__all__ = ["BIAS_TIME", "KalmanObserver", "NOISE_CORRELATION", "NOISE_EXCESS", "NOISE_WINDOW",
           "NoiseDetector", "OBSERVER_LEVEL", "WHITE_SHARE", "Z_OBSERVER"]

#: Residuals the noise test is taken over, and the fewest before it may fire.
NOISE_WINDOW = 10
NOISE_MIN_STEPS = 6
#: Mean square (in calibrated-bound units) above which residuals are too large for the model.
NOISE_EXCESS = 9.0
#: Pooled lag-one correlation at or below which large residuals read as measurement noise.
NOISE_CORRELATION = -0.25
#: The per-dimension level of the observer's ``e_s`` and its normal quantile
#: (``Phi^-1((1 + 0.995) / 2)``).
OBSERVER_LEVEL = 0.995
Z_OBSERVER = 2.807
#: Share of the calibrated ``e_sdot`` taken as the white part of the model error (std).
WHITE_SHARE = 0.5
#: Seconds over which the bias part may wander by one calibrated ``e_sdot``.
BIAS_TIME = 1.0
#: Exponential averaging factor of the innovation-based noise estimate.
NOISE_AVERAGING = 0.1


class NoiseDetector:
    """Measurement noise beyond the calibrated bounds, from the model's residuals (module
    docstring). ``e_sdot`` ``(n,)``: the calibrated bound; ``dt``: the control period."""

    def __init__(self, e_sdot: np.ndarray, dt: float, window: int = NOISE_WINDOW) -> None:
        self.e_sdot = np.asarray(e_sdot, dtype=np.float64)
        self.dt = float(dt)
        self._q = RowWindow(window, self.e_sdot.shape)   # the normalised residuals
        self.reset()

    def reset(self) -> None:
        """Forget the residuals (a new episode)."""
        self._q.clear()
        self.detected = False
        self.noise_std = np.zeros(self.e_sdot.shape)
        self.correlation = 0.0

    def update(self, residual: np.ndarray) -> bool:
        """Add one derivative residual ``(n,)`` (m/s, signed); returns whether noise is detected
        now (it stays detected for the episode)."""
        self._q.push(residual / self.e_sdot)
        if self.detected or len(self._q) < NOISE_MIN_STEPS:
            return self.detected
        q = self._q.arrays()[0]
        qq = q * q
        ms = qq.mean(axis=0)
        den = float(qq.sum())
        self.correlation = float((q[1:] * q[:-1]).sum()) / den if den > 0 else 0.0
        if ms.max() > NOISE_EXCESS and self.correlation <= NOISE_CORRELATION:
            self.detected = True
            self.noise_std = np.sqrt(ms * (self.e_sdot * self.dt) ** 2 / 2.0)
        return self.detected


class KalmanObserver:
    """Kalman filter with a bias state on a control-affine model (module docstring).

    Args:
        e_sdot, e_s: the calibrated bounds ``(n,)``.
        dt: the control period.
        noise_std: the declared measurement noise (metres, a standard deviation per dimension,
            scalar or ``(n,)``), or ``None`` (estimated; :meth:`start` takes the first guess).

    After :meth:`start` and each :meth:`step`: ``estimate`` ``(n,)``, ``e_s`` ``(n,)``,
    ``noise_std`` ``(n,)`` and ``bias``, ``bias_std`` ``(n,)``.
    """

    def __init__(self, e_sdot: np.ndarray, e_s: np.ndarray | None, dt: float,
                 noise_std: float | np.ndarray | None = None) -> None:
        self.e_sdot = np.asarray(e_sdot, dtype=np.float64)
        n = self.n = self.e_sdot.size
        self.e_s_cal = np.zeros(n) if e_s is None else np.asarray(e_s, dtype=np.float64)
        self.dt = float(dt)
        self.declared = None if noise_std is None else np.broadcast_to(
            np.asarray(noise_std, dtype=np.float64), (n,)).copy()
        self._r_floor = self.e_s_cal ** 2 / 3.0
        q = np.zeros(2 * n)
        q[:n] = (WHITE_SHARE * self.dt * self.e_sdot) ** 2
        q[n:] = self.e_sdot ** 2 * self.dt / BIAS_TIME
        self._q = np.diag(q)
        self._f = np.eye(2 * n)
        self._f[:n, n:] = self.dt * np.eye(n)
        self.engaged = False

    def start(self, z: np.ndarray, noise_std: np.ndarray | None = None) -> None:
        """Engage at measurement ``z``; ``noise_std``: a first guess of the noise (used when
        none was declared)."""
        n = self.n
        guess = self.declared if self.declared is not None else (
            np.zeros(n) if noise_std is None else np.asarray(noise_std, dtype=np.float64))
        self._r = np.maximum(guess ** 2, self._r_floor)
        self.xi = np.concatenate((np.asarray(z, dtype=np.float64), np.zeros(n)))
        p = np.zeros(2 * n)
        p[:n] = self._r
        p[n:] = self.e_sdot ** 2
        self.P = np.diag(p)
        self.engaged = True
        self._summarise()

    def step(self, drift: np.ndarray, z: np.ndarray, df: np.ndarray | None = None) -> None:
        """One predict (``drift = f + g u`` at the estimate, the model's derivative under the
        command in effect; ``df``: its state Jacobian, optional) and update on measurement
        ``z``."""
        n, dt = self.n, self.dt
        xi = self.xi
        x = xi[:n] + dt * (drift + xi[n:])
        F = self._f
        if df is not None:
            F = F.copy()
            F[:n, :n] += dt * df
        P = F @ self.P @ F.T + self._q
        nu = z - x
        pxx = np.diag(P)[:n]
        if self.declared is None:
            est = (1.0 - NOISE_AVERAGING) * self._r + NOISE_AVERAGING * (nu * nu - pxx)
            self._r = np.maximum(est, self._r_floor)
        else:
            est = (1.0 - NOISE_AVERAGING) * self._r + NOISE_AVERAGING * (nu * nu - pxx)
            self._r = np.maximum(est, self.declared ** 2)
        S = P[:n, :n] + np.diag(self._r)
        K = np.linalg.solve(S, P[:n, :]).T                     # (2n, n) = P H^T S^-1
        self.xi = np.concatenate((x, xi[n:])) + K @ nu
        P = P - K @ P[:n, :]
        self.P = 0.5 * (P + P.T)
        self._summarise()

    def _summarise(self) -> None:
        n = self.n
        d = np.sqrt(np.maximum(np.diag(self.P), 0.0))
        self.estimate = self.xi[:n].copy()
        self.e_s = np.maximum(self.e_s_cal, Z_OBSERVER * d[:n])
        self.bias = self.xi[n:].copy()
        self.bias_std = d[n:]
        self.noise_std = np.sqrt(self._r)

    def excess(self) -> np.ndarray:
        """The signed model-error evidence for the bound adaptation (module docstring)."""
        mag = np.abs(self.bias)
        spread = Z_CONF * self.bias_std
        significant = mag - spread > self.e_sdot
        return np.where(significant, np.sign(self.bias) * (mag + spread), 0.0)
