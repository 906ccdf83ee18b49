"""What one step of :class:`~ssp_gym.safety.SafetyFilter` did: :class:`FilterResult`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ACTIVE_TOL", "CHANGE_TOL", "FilterResult"]

#: A row counts as active (tight) at the applied action when its normalised residual is above
#: ``-ACTIVE_TOL``; an action differs from the nominal beyond ``CHANGE_TOL``.
ACTIVE_TOL = 1e-7
CHANGE_TOL = 1e-9


@dataclass
class FilterResult:
    """What one filter step did.

    Attributes
    ----------
    action: the applied (safe) action ``(m,)``.
    nominal: the requested action ``a_des``.
    status: ``"ok"``, ``"relaxed"`` (behavioural rows relaxed) or ``"fallback"`` (braking).
    fallback: ``None`` or the fallback used (``"max_margin"`` / ``"zero"``).
    qp_status: proxsuite's status of the last QP solved (``"closed_form"`` when the box-clipped
        nominal action already met every row, so no solver call was needed).
    solve_time: wall time of the whole filter step, seconds.
    iterations: proxsuite iterations of the last QP (0 for the closed form).
    barrier_values: ``b(s)`` per row (spatial rows first, then behavioural).
    slack: slack of each behavioural row (zeros unless relaxed).
    behavioural: which rows are behavioural.
    residual: ``G_i a - h_i`` per row at the applied action, rows normalised (``<= 0`` holds).

    Derived (computed on access, to keep the hot path short): ``intervened``, ``active``,
    ``active_low``, ``active_high``, ``max_violation`` (worst spatial residual: ``<= ~0`` unless
    the fallback was needed), ``relaxed``.
    """

    action: np.ndarray
    nominal: np.ndarray
    status: str
    fallback: str | None
    qp_status: str
    solve_time: float
    iterations: int
    barrier_values: np.ndarray
    slack: np.ndarray
    behavioural: np.ndarray = field(repr=False)
    residual: np.ndarray = field(repr=False)
    action_low: np.ndarray = field(repr=False)
    action_high: np.ndarray = field(repr=False)

    @property
    def intervened(self) -> bool:
        """Whether the applied action differs from the nominal one (beyond 1e-9)."""
        return bool(np.abs(self.action - self.nominal).max() > CHANGE_TOL)

    @property
    def active(self) -> np.ndarray:
        """Which CBF rows are tight at the applied action."""
        return self.residual >= -ACTIVE_TOL

    @property
    def active_low(self) -> np.ndarray:
        """Which lower action bounds are active."""
        return self.action <= self.action_low + CHANGE_TOL

    @property
    def active_high(self) -> np.ndarray:
        """Which upper action bounds are active."""
        return self.action >= self.action_high - CHANGE_TOL

    @property
    def max_violation(self) -> float:
        """Worst normalised residual over the spatial rows (0 if there are none)."""
        spatial = self.residual[~self.behavioural]
        return float(spatial.max()) if spatial.size else 0.0

    @property
    def relaxed(self) -> bool:
        """Whether the hard problem was infeasible (``status != "ok"``)."""
        return self.status != "ok"

    def as_dict(self) -> dict:
        """Plain-python summary (for ``info["safety"]``)."""
        return {
            "nominal_action": self.nominal.copy(),
            "action": self.action.copy(),
            "intervened": self.intervened,
            "status": self.status,
            "fallback": self.fallback,
            "qp_status": self.qp_status,
            "solve_time": self.solve_time,
            "barrier_values": self.barrier_values.copy(),
            "active": self.active.copy(),
            "slack": self.slack.copy(),
            "max_violation": self.max_violation,
        }
