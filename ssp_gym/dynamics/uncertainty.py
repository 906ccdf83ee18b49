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

:class:`ErrorBounds` stores both as **per-dimension** bounds on the absolute error (``e_sdot``,
``e_s``: the sound inputs for a robust barrier term ``|grad b|^T e``) and as the paper's
**scalar** L1 forms ``E_sdot`` and ``E_s`` (bounds on ``||err_t||_1``, used as
``|grad b|_inf * E``).

**How the bounds are obtained and checked.** :func:`calibrate_bounds` (``method="conformal"``)
calibrates them by split conformal prediction on transitions the model was not fitted on; the
ranks and quantiles, what they guarantee and what they do not are in
:mod:`ssp_gym.dynamics.conformal`. :func:`coverage` measures how many fresh transitions the
bounds cover; the :class:`~ssp_gym.dynamics.coverage_stats.Coverage` it returns and the tests of
"coverage >= level" on it are in :mod:`ssp_gym.dynamics.coverage_stats`. Both modules' names are
re-exported here (``__all__``), where they lived before.

``method="max"`` (:func:`quantify_uncertainty`) is the plain maximum over held-out transitions
(times ``margin``): no stated coverage; kept for small data sets and old checkpoints, whose
bounds load as ``"max"``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ssp_gym.data.episodes import Episode, Transitions, episodes_to_transitions
from ssp_gym.dynamics.conformal import (
    check_confidence,
    check_level,
    clustered_quantile,
    conformal_quantile,
    conformal_rank,
    min_calibration_size,
    statement_confidence,
)
from ssp_gym.dynamics.coverage_stats import (
    Coverage,
    clustered_p_value,
    coverage_p_value,
    holm_below_level,
    miss_se,
)

if TYPE_CHECKING:
    from ssp_gym.dynamics.model import ControlAffineODE

# With the names of ssp_gym.dynamics.conformal and .coverage_stats, which lived here before.
__all__ = [
    "ErrorBounds",
    "Coverage",
    "BOUND_METHODS",
    "DEFAULT_COVERAGE_LEVEL",
    "calibrate_bounds",
    "clustered_quantile",
    "conformal_quantile",
    "conformal_rank",
    "min_calibration_size",
    "prediction_errors",
    "quantify_uncertainty",
    "coverage",
    "coverage_p_value",
    "clustered_p_value",
    "holm_below_level",
    "statement_confidence",
]

#: How :class:`ErrorBounds` were obtained.
BOUND_METHODS: tuple[str, ...] = ("max", "conformal")
#: The default stated coverage of calibrated bounds.
DEFAULT_COVERAGE_LEVEL = 0.995

@dataclass(frozen=True)
class ErrorBounds:
    """Bounds on the model errors, measured on transitions the model was not fitted on.

    Attributes:
        e_sdot: ``(n,)`` bound on ``|sdot*_i - sdot_hat_i|`` per state dimension.
        e_s: ``(n,)`` bound on ``|s_{t+1,i} - s_hat_{t+1,i}|`` per dimension.
        E_sdot: the paper's scalar bound on ``||sdot*_t - sdot_hat_t||_1``.
        E_s: the paper's scalar bound on ``||s_{t+1} - s_hat_{t+1}||_1``.
        num_transitions: how many transitions the bounds were computed from.
        margin: the factor the raw bounds were multiplied by (1.0: none).
        finite_difference: how ``sdot*`` was computed (always ``"forward"``, see module doc).
        method: ``"conformal"`` (split conformal at ``level``: :mod:`ssp_gym.dynamics.conformal`)
            or ``"max"``
            (the maxima, no stated coverage).
        level: the stated per-dimension coverage of a conformal bound (``None`` for ``"max"``).
        n_cal: calibration transitions of a conformal bound (``None`` for ``"max"``).
        confidence: for a training-conditional conformal bound, the probability (over the
            calibration draw) that its coverage is at least ``level``; ``None``: the marginal
            rule (coverage ``>= level`` on average over calibration draws).
        n_episodes: the calibration episodes when the training-conditional rank treated them
            as the independent draws
            (:func:`~ssp_gym.dynamics.conformal.clustered_quantile`); ``None``: the transitions
            were treated as independent.
        family: for a simultaneous bound, the number of statements (sources x (2 per-dimension
            bounds + 2 scalars)) ``1 - confidence`` was split over, so that all of them hold
            at once with probability ``>= confidence`` (:mod:`ssp_gym.dynamics.conformal`);
            ``None``: each statement holds with probability ``>= confidence`` on its own.
    """

    e_sdot: np.ndarray
    e_s: np.ndarray
    E_sdot: float
    E_s: float
    num_transitions: int
    margin: float = 1.0
    finite_difference: str = "forward"
    method: str = "max"
    level: float | None = None
    n_cal: int | None = None
    confidence: float | None = None
    n_episodes: int | None = None
    family: int | None = None

    def __post_init__(self) -> None:
        if self.method not in BOUND_METHODS:
            raise ValueError(f"method must be one of {BOUND_METHODS}, got {self.method!r}")
        for name in ("e_sdot", "e_s"):  # a filter adds these to its margins: NaN or < 0 is unsafe
            values = np.asarray(getattr(self, name), dtype=np.float64)
            if values.ndim != 1 or not np.all(np.isfinite(values)) or np.any(values < 0):
                raise ValueError(f"{name} must be a 1-D list of finite non-negative bounds, got "
                                 f"{values.tolist()}")
        if np.shape(self.e_sdot) != np.shape(self.e_s):
            raise ValueError(f"e_sdot and e_s must have one entry per state dimension each, got "
                             f"{np.size(self.e_sdot)} and {np.size(self.e_s)}")
        for name in ("E_sdot", "E_s", "margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.method == "conformal" and (self.level is None or self.n_cal is None):
            raise ValueError("conformal bounds need their level and n_cal")
        if self.level is not None:
            check_level(self.level)
        check_confidence(self.confidence)
        if self.family is not None and (self.confidence is None or self.family < 1):
            raise ValueError("a simultaneous bound (family) needs a confidence and family >= 1,"
                             f" got family={self.family}, confidence={self.confidence}")

    @property
    def statement_confidence(self) -> float | None:
        """The confidence each (source, dimension) bound was computed at (``confidence``
        itself unless the bound is simultaneous)."""
        if self.confidence is None or self.family is None:
            return self.confidence
        return statement_confidence(self.confidence, self.family)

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
            method=self.method,
            level=self.level,
            n_cal=self.n_cal,
            confidence=self.confidence,
            n_episodes=self.n_episodes,
            family=self.family,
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
            "method": self.method,
            "level": None if self.level is None else float(self.level),
            "n_cal": None if self.n_cal is None else int(self.n_cal),
            "confidence": None if self.confidence is None else float(self.confidence),
            "n_episodes": None if self.n_episodes is None else int(self.n_episodes),
            "family": None if self.family is None else int(self.family),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ErrorBounds:
        """Inverse of :meth:`to_dict` (dicts written before ``method``/``level``/``n_cal``
        existed load as ``method="max"``)."""
        level, n_cal, conf = d.get("level"), d.get("n_cal"), d.get("confidence")
        n_eps, family = d.get("n_episodes"), d.get("family")
        return cls(
            e_sdot=np.asarray(d["e_sdot"], dtype=np.float64),
            e_s=np.asarray(d["e_s"], dtype=np.float64),
            E_sdot=float(d["E_sdot"]),
            E_s=float(d["E_s"]),
            num_transitions=int(d["num_transitions"]),
            margin=float(d.get("margin", 1.0)),
            finite_difference=str(d.get("finite_difference", "forward")),
            method=str(d.get("method", "max")),
            level=None if level is None else float(level),
            n_cal=None if n_cal is None else int(n_cal),
            confidence=None if conf is None else float(conf),
            n_episodes=None if n_eps is None else int(n_eps),
            family=None if family is None else int(family),
        )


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


CalibrationData = Sequence[Episode] | Transitions | Mapping[str, Sequence[Episode] | Transitions]


def calibrate_bounds(
    model: ControlAffineODE,
    data: CalibrationData,
    level: float = DEFAULT_COVERAGE_LEVEL,
    confidence: float | None = None,
    by_episode: bool = True,
    simultaneous: bool = False,
) -> ErrorBounds:
    """Split-conformal :class:`ErrorBounds` at ``level`` on calibration ``data``.

    ``data`` must not have been used to fit ``model`` (:mod:`ssp_gym.dynamics.conformal` states
    the guarantee and its limits); it should cover the states and actions the guarded policies
    visit.

    ``data`` may be a mapping ``{source: episodes}`` (e.g. one entry per behaviour of
    :mod:`ssp_gym.data.behaviours`): each source is then calibrated on its own and the bounds
    are the element-wise maxima over the sources ("group-conditional" split conformal), so the
    coverage statement holds for a fresh transition of *each* source separately, not only for
    the pooled mix (where a rare hard source could be covered less often). Every source needs
    :func:`~ssp_gym.dynamics.conformal.min_calibration_size` transitions.

    ``confidence``: use the training-conditional rank
    (:func:`~ssp_gym.dynamics.conformal.conformal_rank`), so that each source's coverage is ``>=
    level`` with probability ``>= confidence`` over the calibration draw rather than only on
    average. ``by_episode`` (with a ``confidence``): treat the episodes, not the transitions, as the
    independent draws (:func:`~ssp_gym.dynamics.conformal.clustered_quantile`,
    :mod:`ssp_gym.dynamics.conformal`); ``False``: the i.i.d. rank. ``simultaneous`` (with a
    ``confidence``): every source's per-dimension bounds and scalars hold *together* with
    probability ``>= confidence`` (Bonferroni over the ``family`` of statements, recorded in the
    bounds; :mod:`ssp_gym.dynamics.conformal`), rather than each on its own.
    """
    level = check_level(level)
    confidence = check_confidence(confidence)
    groups = dict(data) if isinstance(data, Mapping) else {"all": data}
    if not groups:
        raise ValueError("calibration data is empty")
    if simultaneous and confidence is None:
        raise ValueError("simultaneous bounds need a confidence (the marginal rule has none)")
    family = len(groups) * (2 * model.n_state + 2) if simultaneous else None
    each = None if confidence is None else (
        statement_confidence(confidence, family) if family else confidence)
    clustered = by_episode and confidence is not None
    parts = []
    for name, group in groups.items():
        tr = _as_transitions(model, group)
        err_sdot, err_s = model.transition_errors(tr.states, tr.actions, tr.next_states)
        a_sd, a_s = np.abs(err_sdot), np.abs(err_s)
        ids = tr.episode_ids

        def bound(x: np.ndarray, ids: np.ndarray = ids) -> np.ndarray:
            if clustered:
                return clustered_quantile(x, ids, level, each)
            return conformal_quantile(x, level, each)
        try:
            parts.append((
                bound(a_sd), bound(a_s),
                float(bound(a_sd.sum(axis=1))), float(bound(a_s.sum(axis=1))),
                int(a_s.shape[0]), int(np.unique(ids).size),
            ))
        except ValueError as exc:
            raise ValueError(f"calibration source {name!r}: {exc}") from exc
    n_cal = sum(p[4] for p in parts)
    return ErrorBounds(
        e_sdot=np.max([p[0] for p in parts], axis=0),
        e_s=np.max([p[1] for p in parts], axis=0),
        E_sdot=max(p[2] for p in parts),
        E_s=max(p[3] for p in parts),
        num_transitions=n_cal,
        method="conformal",
        level=level,
        n_cal=n_cal,
        confidence=confidence,
        n_episodes=sum(p[5] for p in parts) if clustered else None,
        family=family,
    )


def quantify_uncertainty(
    model: ControlAffineODE, data: Sequence[Episode] | Transitions, margin: float = 1.0
) -> ErrorBounds:
    """The maxima of the errors on held-out ``data`` times ``margin`` >= 1 (``method="max"``,
    no stated coverage; :func:`calibrate_bounds` gives one)."""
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
    tr = _as_transitions(model, data)
    err_sdot, err_s = model.transition_errors(tr.states, tr.actions, tr.next_states)
    a_sd, a_s = np.abs(err_sdot), np.abs(err_s)
    tiny = np.finfo(np.float64).tiny
    n_eps, se_sd = miss_se(a_sd > b.e_sdot, tr.episode_ids)
    _, se_s = miss_se(a_s > b.e_s, tr.episode_ids)
    return Coverage(
        sdot_per_dim=float(np.mean(np.all(a_sd <= b.e_sdot, axis=1))),
        s_per_dim=float(np.mean(np.all(a_s <= b.e_s, axis=1))),
        sdot_l1=float(np.mean(a_sd.sum(axis=1) <= b.E_sdot)),
        s_l1=float(np.mean(a_s.sum(axis=1) <= b.E_s)),
        max_ratio_sdot=float(np.max(a_sd / np.maximum(b.e_sdot, tiny))),
        max_ratio_s=float(np.max(a_s / np.maximum(b.e_s, tiny))),
        num_transitions=int(a_s.shape[0]),
        sdot_dims=tuple(float(x) for x in np.mean(a_sd <= b.e_sdot, axis=0)),
        s_dims=tuple(float(x) for x in np.mean(a_s <= b.e_s, axis=0)),
        num_episodes=n_eps,
        sdot_se=tuple(float(x) for x in se_sd) if n_eps >= 2 else (),
        s_se=tuple(float(x) for x in se_s) if n_eps >= 2 else (),
    )
