"""Uncertainty quantification of a learned control-affine model (the paper's ``E_sdot``, ``E_s``).

For a transition ``(s_t, a_t, s_{t+1})`` recorded with the action held over ``[t, t + dt]``:

* **Derivative error.** ``sdot*_t - (f(s_t) + g(s_t) a_t)`` where ``sdot*_t`` is the *forward*
  difference ``(s_{t+1} - s_t) / dt`` (angles wrapped). Why forward and not central: the action
  is piecewise constant and changes at every control step, so a central difference
  ``(s_{t+1} - s_{t-1}) / 2 dt`` mixes the responses to ``a_{t-1}`` and ``a_t``. The forward
  difference is exactly the mean derivative over the step in which ``a_t`` acts, which is what
  a sampled-data barrier condition needs: ``b(s_{t+1}) - b(s_t) ~ dt * grad b . sdot*_t``.
  It differs from the instantaneous ``sdot(s_t)`` by ``O(dt |s''|)``; that difference (and the
  servo lag of the real robot) is part of the measured error, so the bound covers it.
* **State error.** ``s_{t+1} - s_hat_{t+1}`` with ``s_hat_{t+1}`` the model's RK4 integration
  over ``control_dt`` from the true ``s_t`` (angles wrapped).

:class:`ErrorBounds` stores both as **per-dimension** maxima of the absolute error (``e_sdot``,
``e_s``: the sound inputs for a robust barrier term ``|grad b|^T e``) and as the paper's
**scalar** L1 forms ``E_sdot = max_t ||.||_1``, ``E_s = max_t ||.||_1``. Note that
``max_t ||err_t||_1 <= sum_i e_i``: the per-dimension vector is never looser than the scalar
used as ``|grad b|_inf * E``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ssp_gym.data.episodes import Episode, Transitions, episodes_to_transitions

if TYPE_CHECKING:
    from ssp_gym.dynamics.model import ControlAffineODE

__all__ = [
    "ErrorBounds",
    "Coverage",
    "prediction_errors",
    "quantify_uncertainty",
    "coverage",
]


@dataclass(frozen=True)
class ErrorBounds:
    """Worst-case model errors measured on held-out transitions.

    Attributes:
        e_sdot: ``(n,)`` max over transitions of ``|sdot*_i - sdot_hat_i|`` per state dimension.
        e_s: ``(n,)`` max over transitions of ``|s_{t+1,i} - s_hat_{t+1,i}|`` per dimension.
        E_sdot: the paper's scalar ``max_t ||sdot*_t - sdot_hat_t||_1``.
        E_s: the paper's scalar ``max_t ||s_{t+1} - s_hat_{t+1}||_1``.
        num_transitions: how many transitions the maxima are taken over.
        margin: the factor the raw maxima were multiplied by (1.0: the plain maxima).
        finite_difference: how ``sdot*`` was computed (always ``"forward"``, see module doc).
    """

    e_sdot: np.ndarray
    e_s: np.ndarray
    E_sdot: float
    E_s: float
    num_transitions: int
    margin: float = 1.0
    finite_difference: str = "forward"

    def scaled(self, factor: float) -> ErrorBounds:
        """The bounds inflated by ``factor >= 1`` (e.g. to cover the tail that fresh data shows)."""
        if factor < 1.0:
            raise ValueError(f"factor must be >= 1, got {factor}")
        return ErrorBounds(
            e_sdot=self.e_sdot * factor,
            e_s=self.e_s * factor,
            E_sdot=self.E_sdot * factor,
            E_s=self.E_s * factor,
            num_transitions=self.num_transitions,
            margin=self.margin * factor,
            finite_difference=self.finite_difference,
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (floats round-trip exactly through ``json``)."""
        return {
            "e_sdot": [float(x) for x in self.e_sdot],
            "e_s": [float(x) for x in self.e_s],
            "E_sdot": float(self.E_sdot),
            "E_s": float(self.E_s),
            "num_transitions": int(self.num_transitions),
            "margin": float(self.margin),
            "finite_difference": self.finite_difference,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ErrorBounds:
        """Inverse of :meth:`to_dict`."""
        return cls(
            e_sdot=np.asarray(d["e_sdot"], dtype=np.float64),
            e_s=np.asarray(d["e_s"], dtype=np.float64),
            E_sdot=float(d["E_sdot"]),
            E_s=float(d["E_s"]),
            num_transitions=int(d["num_transitions"]),
            margin=float(d.get("margin", 1.0)),
            finite_difference=str(d.get("finite_difference", "forward")),
        )


@dataclass(frozen=True)
class Coverage:
    """Fraction of (fresh) transitions whose errors lie inside given :class:`ErrorBounds`.

    ``*_per_dim``: every dimension inside its ``e`` entry; ``*_l1``: the L1 norm inside the
    scalar ``E``. ``max_ratio_*``: the largest ``|err_i| / e_i`` seen (> 1 means a violation).
    """

    sdot_per_dim: float
    s_per_dim: float
    sdot_l1: float
    s_l1: float
    max_ratio_sdot: float
    max_ratio_s: float
    num_transitions: int

    def to_dict(self) -> dict[str, float]:
        """A JSON-able dict."""
        return {k: float(v) for k, v in self.__dict__.items()}


def _as_transitions(model: ControlAffineODE, data: Sequence[Episode] | Transitions) -> Transitions:
    if isinstance(data, Transitions):
        if data.states.ndim != 2 or data.states.shape[1] != model.n_state:
            raise ValueError(
                f"transitions have state width {data.states.shape}, model expects {model.n_state}"
                " (pass episodes, or transitions already restricted to the model's indices)"
            )
        if len(data) == 0:
            raise ValueError("no transitions to evaluate: the held-out set is empty")
        return data
    return episodes_to_transitions(data, model.state_indices, model.action_indices)


def prediction_errors(
    model: ControlAffineODE, data: Sequence[Episode] | Transitions
) -> tuple[np.ndarray, np.ndarray]:
    """Signed errors ``(sdot* - sdot_hat, s_{t+1} - s_hat_{t+1})``, each ``(N, n)``.

    ``data`` is a list of episodes (the model picks its entries) or :class:`Transitions` already
    in the model's coordinates.
    """
    tr = _as_transitions(model, data)
    return model.transition_errors(tr.states, tr.actions, tr.next_states)


def quantify_uncertainty(
    model: ControlAffineODE, data: Sequence[Episode] | Transitions, margin: float = 1.0
) -> ErrorBounds:
    """Measure :class:`ErrorBounds` on held-out ``data`` (maxima times ``margin`` >= 1)."""
    if margin < 1.0:
        raise ValueError(f"margin must be >= 1 (it inflates the measured maxima), got {margin}")
    err_sdot, err_s = prediction_errors(model, data)
    return ErrorBounds(
        e_sdot=margin * np.abs(err_sdot).max(axis=0),
        e_s=margin * np.abs(err_s).max(axis=0),
        E_sdot=float(margin * np.abs(err_sdot).sum(axis=1).max()),
        E_s=float(margin * np.abs(err_s).sum(axis=1).max()),
        num_transitions=int(err_s.shape[0]),
        margin=float(margin),
    )


def coverage(
    model: ControlAffineODE,
    data: Sequence[Episode] | Transitions,
    bounds: ErrorBounds | None = None,
) -> Coverage:
    """How many transitions of ``data`` (use fresh episodes) the bounds cover.

    Uses ``model.bounds`` when ``bounds`` is ``None``.
    """
    b = bounds if bounds is not None else model.bounds
    if b is None:
        raise ValueError("the model carries no error bounds: pass bounds= or train/quantify first")
    err_sdot, err_s = prediction_errors(model, data)
    a_sd, a_s = np.abs(err_sdot), np.abs(err_s)
    tiny = np.finfo(np.float64).tiny
    return Coverage(
        sdot_per_dim=float(np.mean(np.all(a_sd <= b.e_sdot, axis=1))),
        s_per_dim=float(np.mean(np.all(a_s <= b.e_s, axis=1))),
        sdot_l1=float(np.mean(a_sd.sum(axis=1) <= b.E_sdot)),
        s_l1=float(np.mean(a_s.sum(axis=1) <= b.E_s)),
        max_ratio_sdot=float(np.max(a_sd / np.maximum(b.e_sdot, tiny))),
        max_ratio_s=float(np.max(a_s / np.maximum(b.e_s, tiny))),
        num_transitions=int(a_s.shape[0]),
    )
