"""The model a safety filter's QP uses once the actuator is identified: delay, gain and lag.

:mod:`ssp_gym.wrappers.identify` estimates, per action axis, the plant's

    ``u_t = pole * u_{t-1} + (1 - pole) * sat(gain * a_{t-delay})``,  ``sdot = f(s) + g(s) u``

(``sat``: the clip to the action box). A :class:`PlantCorrection` holds one such estimate; this
module turns it into what the robust CBF-QP needs, with the rows built as always
(:mod:`ssp_gym.safety.cbf`) from a corrected ``f``, ``g`` at a corrected state.

**Saturation-exact action change.** Where the plant may clip its command at the action box
(``sat``; an axis whose measured command was never beyond the box), the QP's variable is
``v = clip(max(gain, 1) a)`` in the same action box. For ``gain >= 1`` the plant applies
``sat(gain a) = v`` (``a = v / gain`` is in the box and never saturates); for ``gain < 1`` it
applies ``gain a = gain v``. So the plant's command is exactly ``min(gain, 1) v`` for every
``v`` in the box, whether or not it clips: the rows need no saturation term, the box stays the
filter's, and a stronger actuator's clip (a full command that cannot move faster) is not
mistaken for authority the QP could use. The nominal is mapped the same way (``v_des =
clip(max(gain, 1) a_des)``, what a clipping plant does with it) and the applied action back
(``a = v / max(gain, 1)``). On an axis seen to move beyond the box (``unclipped``: a plant
with a larger step per unit action) the variable is the action itself and the plant's command
``gain v``, the full box usable.

**Corrected dynamics at the QP's state** (:func:`corrected_dynamics`). The action chosen now
acts through ``u = pole u_prev + (1 - pole) min(gain, 1) v``, so

    ``f' = f + g (pole * u_prev)``,  ``g' = g diag((1 - pole) min(gain, 1))``,

with Jacobians ``df' = df + sum_k dg[:, k, :] pole_k u_prev_k`` and ``dg' = dg`` scaled per
action column: a control-affine model again, so the robust rows, their state box and the
sampled-data argument hold as for the model (with the bounds below).

**Delay: predict the state at which the action takes effect** (:func:`predict`). With a delay
``d`` the action chosen at step ``t`` moves the plant during step ``t + d``; the steps before are
driven by the ``d`` actions already sent (the queue). The QP therefore constrains the state
``s_{t+d}``, predicted by rolling the corrected model forward over the queue from the current
state, as predictor-based CBFs for input delay do (Molnar, Kiss, Ames, Orosz 2022). The
prediction's error is bounded per dimension by the recursion

    ``r_0 = 0``,  ``r_{j+1} = r_j + dt (|df| r_j + e_sdot + |g| du_j)``

(``|df| r_j``: the first-order growth of an earlier error through the drift; ``e_sdot``: one
step's model error; ``du_j``: the command's uncertainty from the gain's confidence interval),
and the QP's state box grows by ``r_d``: it holds for the true ``s_{t+d}`` whenever the model
error stays within ``e_sdot`` over the ``d`` steps (to first order in ``r``). The safety of the
steps ``t .. t + d - 1`` was decided by the QPs that sent the queued actions.

**Remaining uncertainty.** The gain's confidence interval enters the rows as the actuator-gain
tolerance ``gain_max`` (:func:`ssp_gym.safety.cbf.gain_robust_h`): ``max(gain_hi / gain)``
over the axes. An axis the identification has not reached while another differs from the
model takes the median gain of those and their largest upper bound (an actuator fault seen on
one axis is assumed on an axis never seen unsaturated; :mod:`ssp_gym.wrappers.online`).
Whatever the corrected model still misses shows in its residuals, which feed the bound
adaptation (:class:`~ssp_gym.wrappers.adapt.BoundAdapter`) as before: inflation stays the
second response.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["PlantCorrection", "apply_command", "corrected_dynamics", "effective", "predict",
           "to_virtual", "from_virtual"]


@dataclass(frozen=True)
class PlantCorrection:
    """One identified actuator (module docstring). ``gain``, ``pole``, ``gain_hi`` ``(m,)``:
    per action axis the gain, the discrete lag pole (``0``: none) and the gain's upper
    confidence bound; ``delay``: control steps; ``gain_max``: the rows' gain tolerance."""

    delay: int
    gain: np.ndarray
    pole: np.ndarray
    gain_hi: np.ndarray
    gain_max: float = 1.0
    unclipped: np.ndarray | None = None
    #: per axis: the action change ``max(gain, 1)`` (1 where unclipped) ...
    scale: np.ndarray = field(init=False, repr=False)
    #: ... and the plant's command per unit of ``v``, ``(1 - pole) min(gain, 1)`` (``gain``
    #: where unclipped)
    authority: np.ndarray = field(init=False, repr=False)
    #: whether this is the uncorrected model (delay 0, gain 1, no lag, no gain tolerance)
    is_model: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        free = (np.zeros(self.gain.shape, dtype=bool) if self.unclipped is None
                else np.asarray(self.unclipped, dtype=bool))
        object.__setattr__(self, "unclipped", free)
        object.__setattr__(self, "scale", np.where(free, 1.0, np.maximum(self.gain, 1.0)))
        object.__setattr__(self, "authority", (1.0 - self.pole) * np.where(
            free, self.gain, np.minimum(self.gain, 1.0)))
        object.__setattr__(self, "is_model", bool(
            self.delay == 0 and not self.pole.any() and np.all(self.gain == 1.0)
            and self.gain_max == 1.0))

    @classmethod
    def model(cls, m: int, delay: int = 0) -> PlantCorrection:
        """The model itself (``gain = 1``, ``pole = 0``) with ``delay``."""
        one = np.ones(m)
        return cls(int(delay), one, np.zeros(m), one)


def effective(corr: PlantCorrection, a: np.ndarray, u_prev: np.ndarray, low: np.ndarray,
              high: np.ndarray) -> np.ndarray:
    """The plant's command ``pole u_prev + (1 - pole) sat(gain a)`` for action ``a`` (no clip
    on the ``unclipped`` axes)."""
    ka = corr.gain * a
    sat = np.where(corr.unclipped, ka, np.minimum(np.maximum(ka, low), high))
    return corr.pole * u_prev + (1.0 - corr.pole) * sat


def to_virtual(corr: PlantCorrection, a_des: np.ndarray, low: np.ndarray,
               high: np.ndarray) -> np.ndarray:
    """The QP's nominal ``v_des = clip(max(gain, 1) a_des)`` (module docstring)."""
    return np.minimum(np.maximum(corr.scale * a_des, low), high)


def from_virtual(corr: PlantCorrection, v: np.ndarray) -> np.ndarray:
    """The action to send for the QP's ``v``: ``v / max(gain, 1)`` (``v`` where unclipped)."""
    return v / corr.scale


def apply_command(f: np.ndarray, g: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``f + g u``: the derivative under the plant's command ``u``."""
    return f + g @ u


def corrected_dynamics(corr: PlantCorrection, u_prev: np.ndarray, f: np.ndarray,
                       g: np.ndarray, df: np.ndarray | None = None,
                       dg: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``f', g', df', dg'`` of the corrected control-affine model in the QP's variable ``v``
    (module docstring); ``u_prev``: the plant's command in the step before the action acts."""
    lag = corr.pole * u_prev
    f2 = f + g @ lag
    g2 = g * corr.authority
    if df is None or dg is None:
        return f2, g2, None, None
    df2 = df + np.einsum("ikl,k->il", dg, lag)
    dg2 = dg * corr.authority[None, :, None]
    return f2, g2, df2, dg2


def predict(model: object, corr: PlantCorrection, s: np.ndarray, queue: list[np.ndarray],
            u_prev: np.ndarray, low: np.ndarray, high: np.ndarray, dt: float,
            e_sdot: np.ndarray | None, gain_sd: np.ndarray | None = None,
            df: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll the corrected model forward from ``s`` over the queued actions (oldest first; the
    first is in effect during the current step): the predicted state at which the next action
    takes effect, the plant's command in the step before it, and the prediction's error radius
    ``r_d`` (module docstring). ``df``: the drift Jacobian at ``s`` (for the error growth)."""
    n = s.shape[0]
    x = s.copy()
    u = u_prev
    radius = np.zeros(n)
    err = np.zeros(n) if e_sdot is None else e_sdot
    grow = None if df is None else np.abs(df)
    for a in queue:
        u = effective(corr, a, u, low, high)
        f, g = model.fg(x)
        step = dt * (err + (np.abs(g) @ (gain_sd * np.abs(a)) if gain_sd is not None else 0.0))
        if grow is not None:
            step = step + dt * (grow @ radius)
        radius = radius + step
        x = x + dt * (f + g @ u)
    return x, u, radius
