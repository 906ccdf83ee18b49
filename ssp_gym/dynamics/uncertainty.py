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

**Calibration (``method="conformal"``, :func:`calibrate_bounds`).** Split conformal prediction
on a calibration set of ``n_cal`` transitions that played no part in fitting the model: for each
state dimension ``i`` the score of a transition is ``|err_i|``, and the bound ``e_i`` is the
``k``-th smallest score with ``k = ceil((n_cal + 1) * level)`` (the scalar ``E`` likewise, with
the L1 norm of the error as score). If the calibration transitions and a new transition are
*exchangeable* (e.g. drawn i.i.d. from the same distribution of states and actions), then
``P(|err_i| <= e_i) >= level`` for the new transition, for every ``i`` separately, whatever the
model and the error distribution (finite-sample, distribution-free; and ``<= level + 1/(n_cal+1)``
when the scores have no ties). It needs ``n_cal >= level / (1 - level)`` (199 at 0.995).

That statement is *marginal*: averaged over the draw of the calibration set, so one particular
calibration set may cover a little less. With ``confidence=c`` the rank is raised to the
*training-conditional* one: the coverage of the bounds actually computed is ``>= level`` with
probability ``>= c`` over the calibration draw (the coverage of the ``k``-th smallest score is
``Beta(k, n_cal + 1 - k)``-distributed; :func:`conformal_rank`).

What it does **not** guarantee:

* coverage of *all* dimensions at once (each ``e_i`` holds marginally; all six hold together with
  probability ``>= 1 - n (1 - level)`` by the union bound), nor of every step of an episode;
* anything conditional on the state: the level is an average over the calibration distribution,
  and some regions (the workspace walls, fast reversals) may be covered less often;
* anything for transitions from *another* distribution: a policy that goes where the calibration
  data never went, a different plant (``plant_config``), delays, noise. The calibration set is
  therefore a mix of behaviours (:mod:`ssp_gym.data.behaviours`: expert, noisy expert, random
  actions) meant to cover where guarded policies go, empirical coverage is reported per source
  on fresh data, and the safety filter inflates the bounds online when residuals exceed them.
  Transitions of one episode are correlated, not independent, so the statement is about a
  transition drawn from the calibration mix, and the empirical coverage is the check.

**Episodes, not transitions, are the independent draws.** The misses of a bound cluster in a
few episodes (a random walk that ends up pressing the tool onto the table contributes a dozen
large errors), so ``n_cal`` transitions from ``J`` episodes carry far less information about
the tail than ``n_cal`` independent ones, and the training-conditional rank above, which
assumes independence, is too low: its coverage falls short of ``level`` more often than
``1 - confidence``. The remedy is many calibration *episodes* (``ssp-gym make-pretrained
dynamics`` uses 1000 per behaviour) and a rank that counts them. With
``confidence`` and episode ids (:func:`clustered_quantile`, the default of
:func:`calibrate_bounds`), the bound is the smallest score ``q`` that the i.i.d. rule allows
*and* whose miss rate on the calibration set stays below ``1 - level`` by the one-sided
``confidence`` quantile of its cluster-robust standard error (the ratio estimator's, with the
episodes as clusters, Student t with ``J - 1`` degrees of freedom). This is a large-sample
(central-limit) statement over episodes, not a finite-sample one; it needs a few dozen episodes
to mean much, and with one transition per episode it is the normal approximation of the
binomial rule.

**All dimensions and sources at once.** A ``confidence`` holds for *each* (source, dimension)
statement on its own, so over many of them some are expected to fall short: with 95 % per
statement and 60 statements (5 sources x 6 dimensions x ``e_sdot`` and ``e_s``), up to about
three bounds are expected to cover less than ``level``. ``simultaneous=True``
(:func:`calibrate_bounds`; the default of ``ssp-gym make-pretrained dynamics``) splits
``1 - confidence`` over the model's ``family`` of statements (Bonferroni: every source's
``e_sdot`` and ``e_s`` per dimension and the two scalars), so that *every* bound of every
source covers at least ``level`` at once with probability ``>= confidence``. It raises the
per-statement confidence (0.95 over 70 statements: 0.99929) and so the bounds a little
(GauzeRetrieve's full-pose model on its 1000 random-action calibration episodes: 1.007x to
1.035x). The fresh-data check is multiple too: :func:`holm_below_level` tests all of a model's
statements together at a family-wise ``alpha`` (Holm's step-down procedure), where
:meth:`Coverage.below_level` tests each one at ``alpha`` and so flags about ``alpha`` of the
statements of a model that meets its level exactly.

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

if TYPE_CHECKING:
    from ssp_gym.dynamics.model import ControlAffineODE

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


def _check_level(level: float) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0.0 < level < 1.0:
        raise ValueError(f"level must be a number in (0, 1), got {level!r}")
    return float(level)


def _check_confidence(confidence: float | None) -> float | None:
    if confidence is None:
        return None
    if (isinstance(confidence, bool) or not isinstance(confidence, (int, float))
            or not 0.0 < confidence < 1.0):
        raise ValueError(f"confidence must be None or a number in (0, 1), got {confidence!r}")
    return float(confidence)


def conformal_rank(n_cal: int, level: float, confidence: float | None = None) -> int:
    """The rank ``k`` (1-based) of the split-conformal bound among ``n_cal`` scores.

    ``confidence=None``: ``k = ceil((n_cal + 1) * level)``, the marginal rule (the coverage,
    averaged over calibration draws, is ``>= level``). A tiny tolerance keeps ``(n + 1) * level``
    that is an integer in exact arithmetic (e.g. ``999 * 0.9``) from rounding up one rank.

    ``confidence=c``: the training-conditional rule, the smallest ``k`` with
    ``P(coverage >= level) >= c`` over calibration draws. For exchangeable continuous scores the
    coverage of the ``k``-th smallest is ``Beta(k, n_cal + 1 - k)``-distributed, and
    ``P(Beta(k, n + 1 - k) >= level) = P(Binomial(n, level) <= k - 1)``.
    Returns ``n_cal + 1`` when no rank suffices (the bound would be infinite).
    """
    level = _check_level(level)
    confidence = _check_confidence(confidence)
    n = int(n_cal)
    if n < 1:
        raise ValueError(f"n_cal must be >= 1, got {n_cal}")
    if confidence is None:
        return int(math.ceil((n + 1) * level - 1e-9))
    j = np.arange(n + 1, dtype=np.float64)
    log_pmf = (math.lgamma(n + 1) - np.array([math.lgamma(x + 1) for x in j])
               - np.array([math.lgamma(n - x + 1) for x in j])
               + j * math.log(level) + (n - j) * math.log1p(-level))
    cdf = np.cumsum(np.exp(log_pmf))
    reach = np.nonzero(cdf >= confidence - 1e-12)[0]
    m = int(reach[0]) if reach.size else n
    return min(m + 1, n + 1)


def min_calibration_size(level: float, confidence: float | None = None) -> int:
    """The smallest ``n_cal`` for which the conformal bound at ``level`` (and ``confidence``)
    is finite (``k <= n_cal``)."""
    level = _check_level(level)
    n = max(1, int(math.floor(level / (1.0 - level))) - 1)
    while conformal_rank(n, level, confidence) > n:
        n = n + 1 if confidence is None else max(n + 1, int(n * 1.05))
    if confidence is not None:  # the doubling overshoots: step back to the smallest
        while n > 1 and conformal_rank(n - 1, level, confidence) <= n - 1:
            n -= 1
    return n


def conformal_quantile(scores: np.ndarray, level: float,
                       confidence: float | None = None) -> np.ndarray:
    """The split-conformal bound of ``scores`` ``(n_cal,)`` or ``(n_cal, d)`` (per column).

    Returns the ``k``-th smallest score, ``k = ceil((n_cal + 1) * level)`` (or the
    training-conditional rank for a ``confidence``: :func:`conformal_rank`; see the module doc
    for what this guarantees). ``ValueError`` when ``n_cal`` is too small (the bound would be
    infinite: :func:`min_calibration_size`), or the scores are not finite.
    """
    a = np.asarray(scores, dtype=np.float64)
    if a.ndim not in (1, 2) or a.shape[0] == 0:
        raise ValueError(f"scores must be (n_cal,) or (n_cal, d) with n_cal >= 1, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("scores contain NaN or inf")
    n = a.shape[0]
    k = conformal_rank(n, level, confidence)
    if k > n:
        what = f"level {level}" + ("" if confidence is None else f", confidence {confidence}")
        raise ValueError(
            f"{n} calibration transitions are too few for a conformal bound at {what}: "
            f"need at least {min_calibration_size(level, confidence)} (or lower the level)"
        )
    return np.partition(a, k - 1, axis=0)[k - 1]


def clustered_quantile(scores: np.ndarray, groups: np.ndarray, level: float,
                       confidence: float) -> np.ndarray:
    """The training-conditional conformal bound of ``scores`` ``(n_cal,)`` or ``(n_cal, d)``
    (per column) when the scores come in correlated groups (``groups (n_cal,)``: the episode of
    each transition): see the module doc.

    Per column: the bound is the ``(i + 1)``-th largest score for the largest ``i`` such that,
    for every ``i' <= i`` excluded scores, the calibration miss rate ``p = i' / n_cal`` plus
    ``t_{confidence, J-1}`` times its cluster-robust standard error
    ``sqrt(sum_j (M_j - p T_j)^2 / (J (J - 1))) / mean(T)`` (``M_j`` misses and ``T_j``
    transitions of group ``j``) is at most ``1 - level``; and never below the i.i.d. bound
    (:func:`conformal_quantile` with ``confidence``). With a single group it is that bound.
    """
    from scipy.stats import t as student_t

    level = _check_level(level)
    confidence = _check_confidence(confidence)
    if confidence is None:
        raise ValueError("clustered_quantile needs a confidence (the marginal rule has none)")
    a = np.asarray(scores, dtype=np.float64)
    one_d = a.ndim == 1
    base = conformal_quantile(a, level, confidence)  # checks shapes and finiteness
    if one_d:
        a = a[:, None]
    n = a.shape[0]
    grp = np.asarray(groups)
    if grp.shape != (n,):
        raise ValueError(f"groups must have shape ({n},), got {grp.shape}")
    _, g = np.unique(grp, return_inverse=True)
    n_groups = int(g.max()) + 1
    if n_groups < 2:
        return base
    sizes = np.bincount(g, minlength=n_groups).astype(np.float64)
    crit = float(student_t.ppf(confidence, n_groups - 1))
    alpha = 1.0 - level
    k_iid = conformal_rank(n, level, confidence)
    n_top = n - k_iid + 1  # the scores above the i.i.d. bound, and that bound
    top = np.argpartition(-a, n_top - 1, axis=0)[:n_top]
    out = np.array(base, dtype=np.float64, ndmin=1, copy=True)
    excluded = np.arange(n_top, dtype=np.float64)
    for c in range(a.shape[1]):
        order = top[np.argsort(-a[top[:, c], c], kind="stable"), c]  # largest first
        misses = np.zeros((n_top, n_groups))
        np.add.at(misses, (np.arange(1, n_top), g[order[:-1]]), 1.0)
        misses = np.cumsum(misses, axis=0)  # row i: misses per group with i scores excluded
        rate = excluded / n
        se = _cluster_se(misses.T, sizes)
        bad = np.nonzero(rate + crit * se > alpha + 1e-12)[0]
        i = int(bad[0]) - 1 if bad.size else n_top - 1
        out[c] = max(out[c], a[order[max(i, 0)], c])
    return out[0] if one_d else out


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
        method: ``"conformal"`` (split conformal at ``level``: see the module doc) or ``"max"``
            (the maxima, no stated coverage).
        level: the stated per-dimension coverage of a conformal bound (``None`` for ``"max"``).
        n_cal: calibration transitions of a conformal bound (``None`` for ``"max"``).
        confidence: for a training-conditional conformal bound, the probability (over the
            calibration draw) that its coverage is at least ``level``; ``None``: the marginal
            rule (coverage ``>= level`` on average over calibration draws).
        n_episodes: the calibration episodes when the training-conditional rank treated them
            as the independent draws (:func:`clustered_quantile`); ``None``: the transitions
            were treated as independent.
        family: for a simultaneous bound, the number of statements (sources x (2 per-dimension
            bounds + 2 scalars)) ``1 - confidence`` was split over, so that all of them hold
            at once with probability ``>= confidence`` (module doc); ``None``: each statement
            holds with probability ``>= confidence`` on its own.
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
            _check_level(self.level)
        _check_confidence(self.confidence)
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


@dataclass(frozen=True)
class Coverage:
    """Fraction of (fresh) transitions whose errors lie inside given :class:`ErrorBounds`.

    ``*_per_dim``: every dimension inside its ``e`` entry at once; ``*_l1``: the L1 norm inside
    the scalar ``E``; ``*_dims``: per dimension, the fraction with ``|err_i| <= e_i`` (what a
    conformal ``level`` is a statement about; ``min_*_dim`` is the worst of them).
    ``max_ratio_*``: the largest ``|err_i| / e_i`` seen (> 1 means a violation).
    ``num_episodes`` and ``*_se``: the episodes the transitions came from and, per dimension,
    the cluster-robust standard error of the miss rate (episodes as clusters; empty when the
    episodes are not known), which :meth:`below_level` tests with.
    """

    sdot_per_dim: float
    s_per_dim: float
    sdot_l1: float
    s_l1: float
    max_ratio_sdot: float
    max_ratio_s: float
    num_transitions: int
    sdot_dims: tuple[float, ...] = ()
    s_dims: tuple[float, ...] = ()
    num_episodes: int = 0
    sdot_se: tuple[float, ...] = ()
    s_se: tuple[float, ...] = ()

    @property
    def min_sdot_dim(self) -> float:
        """The worst per-dimension coverage of ``e_sdot``."""
        return min(self.sdot_dims) if self.sdot_dims else float("nan")

    @property
    def min_s_dim(self) -> float:
        """The worst per-dimension coverage of ``e_s``."""
        return min(self.s_dims) if self.s_dims else float("nan")

    def p_values(self, level: float) -> dict[str, float]:
        """Per dimension (``"sdot[i]"``, ``"s[i]"``), the p-value of "coverage >= ``level``":
        the cluster-robust one (:func:`clustered_p_value`) when the episodes are known (several
        of them), else the exact binomial one (:func:`coverage_p_value`), which treats the
        transitions as independent and so overstates the evidence when misses cluster."""
        out = {}
        clustered = self.num_episodes >= 2 and len(self.sdot_se) == len(self.sdot_dims)
        for name, dims, ses in (("sdot", self.sdot_dims, self.sdot_se),
                                ("s", self.s_dims, self.s_se)):
            for i, c in enumerate(dims):
                out[f"{name}[{i}]"] = (
                    clustered_p_value(c, ses[i], self.num_episodes, level) if clustered
                    else coverage_p_value(c, self.num_transitions, level))
        return out

    def below_level(self, level: float, alpha: float = 0.05) -> list[str]:
        """The dimensions (``"sdot[i]"``, ``"s[i]"``) whose coverage is *significantly* below
        ``level``: the one-sided test of "coverage >= level" of :meth:`p_values` rejects at
        ``alpha``. An empirical coverage a little under ``level`` on a finite fresh set is
        what a coverage of exactly ``level`` gives about half of the time; this names the
        dimensions where the data contradict the stated level."""
        return [k for k, p in self.p_values(level).items() if p < alpha]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict."""
        out: dict[str, Any] = {}
        for k, v in self.__dict__.items():
            out[k] = [float(x) for x in v] if isinstance(v, tuple) else float(v)
        out["min_sdot_dim"] = float(self.min_sdot_dim)
        out["min_s_dim"] = float(self.min_s_dim)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Coverage:
        """Inverse of :meth:`to_dict` (dicts written before the episode fields load without
        them, so their :meth:`p_values` are the binomial ones)."""
        import dataclasses

        kw: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            v = d[f.name]
            if isinstance(v, list):
                kw[f.name] = tuple(float(x) for x in v)
            elif f.name in ("num_transitions", "num_episodes"):
                kw[f.name] = int(v)
            else:
                kw[f.name] = float(v)
        return cls(**kw)


def coverage_p_value(covered: float, n: int, level: float) -> float:
    """p-value of "the coverage is >= ``level``" given the fraction ``covered`` of ``n`` fresh
    transitions: the probability of at least the observed number of misses if each transition
    were missed with probability ``1 - level`` (one-sided exact binomial test; transitions of
    one episode are correlated, so this treats the fresh set as more informative than it is and
    flags a shortfall more readily than an exact account would)."""
    from scipy.stats import binom

    level = _check_level(level)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    misses = int(round((1.0 - float(covered)) * n))
    return float(binom.sf(misses - 1, n, 1.0 - level)) if misses > 0 else 1.0


def clustered_p_value(covered: float, se: float, n_episodes: int, level: float) -> float:
    """p-value of "the coverage is >= ``level``" given the covered fraction of fresh
    transitions from ``n_episodes`` episodes and the cluster-robust standard error ``se`` of
    its miss rate (:func:`coverage` computes both): one-sided, Student t with
    ``n_episodes - 1`` degrees of freedom on ``(miss rate - (1 - level)) / se``. The episodes
    are the independent draws (their transitions are correlated: module doc); a large-sample
    test. ``se == 0`` (no misses, or the same miss rate in every episode) gives 1 when the miss
    rate is within ``1 - level`` and 0 otherwise."""
    from scipy.stats import t as student_t

    level = _check_level(level)
    if n_episodes < 2:
        raise ValueError(f"n_episodes must be >= 2, got {n_episodes}")
    excess = (1.0 - float(covered)) - (1.0 - level)
    if not se > 0.0:
        return 1.0 if excess <= 1e-12 else 0.0
    return float(student_t.sf(excess / float(se), n_episodes - 1))


def statement_confidence(confidence: float, family: int) -> float:
    """The confidence per statement that makes ``family`` statements hold at once with
    probability ``>= confidence`` (Bonferroni: ``1 - (1 - confidence) / family``)."""
    c = _check_confidence(confidence)
    if c is None:
        raise ValueError("statement_confidence needs a confidence")
    if isinstance(family, bool) or not isinstance(family, int) or family < 1:
        raise ValueError(f"family must be an int >= 1, got {family!r}")
    return 1.0 - (1.0 - c) / family


def holm_below_level(coverages: Mapping[str, Coverage], level: float,
                     alpha: float = 0.05) -> dict[str, list[str]]:
    """Per source, the dimensions (``"sdot[i]"``, ``"s[i]"``) whose coverage is significantly
    below ``level`` when *all* the statements of ``coverages`` (``{source: Coverage}``, e.g. one
    model's fresh sets) are tested together at the family-wise error rate ``alpha``: Holm's
    step-down procedure on the p-values of :meth:`Coverage.p_values` (the ``m`` p-values
    sorted, the ``j``-th smallest compared with ``alpha / (m - j + 1)``, stopping at the first
    that is not below). A model meeting ``level`` in every statement is flagged anywhere with
    probability ``<= alpha``; :meth:`Coverage.below_level` tests each statement alone."""
    level = _check_level(level)
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    tests = sorted((p, src, key) for src, cov in coverages.items()
                   for key, p in cov.p_values(level).items())
    out: dict[str, list[str]] = {src: [] for src in coverages}
    m = len(tests)
    for j, (p, src, key) in enumerate(tests):
        if not p < alpha / (m - j):
            break
        out[src].append(key)
    return out


def _cluster_se(misses: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Per column of ``misses (J, k)`` (misses per group), the cluster-robust standard error of
    the pooled miss rate (the ratio estimator's) for groups of ``sizes (J,)``, ``J >= 2``."""
    n_groups = sizes.shape[0]
    rate = misses.sum(axis=0) / sizes.sum()
    resid = misses - sizes[:, None] * rate[None, :]
    return np.sqrt((resid * resid).sum(axis=0) / (n_groups * (n_groups - 1))) / sizes.mean()


def _miss_se(missed: np.ndarray, ids: np.ndarray) -> tuple[int, np.ndarray]:
    """The number of episodes and, per column of ``missed (N, d)`` (bool), the cluster-robust
    standard error of the miss rate with the episodes ``ids (N,)`` as clusters."""
    _, g = np.unique(ids, return_inverse=True)
    n_groups = int(g.max()) + 1 if g.size else 0
    if n_groups < 2:
        return n_groups, np.zeros(missed.shape[1])
    sizes = np.bincount(g, minlength=n_groups).astype(np.float64)
    per = np.zeros((n_groups, missed.shape[1]))
    np.add.at(per, g, missed.astype(np.float64))
    return n_groups, _cluster_se(per, sizes)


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

    ``data`` must not have been used to fit ``model`` (see the module doc for the guarantee
    and its limits); it should cover the states and actions the guarded policies visit.

    ``data`` may be a mapping ``{source: episodes}`` (e.g. one entry per behaviour of
    :mod:`ssp_gym.data.behaviours`): each source is then calibrated on its own and the bounds
    are the element-wise maxima over the sources ("group-conditional" split conformal), so the
    coverage statement holds for a fresh transition of *each* source separately, not only for
    the pooled mix (where a rare hard source could be covered less often). Every source needs
    :func:`min_calibration_size` transitions.

    ``confidence``: use the training-conditional rank (:func:`conformal_rank`), so that each
    source's coverage is ``>= level`` with probability ``>= confidence`` over the calibration
    draw rather than only on average. ``by_episode`` (with a ``confidence``): treat the
    episodes, not the transitions, as the independent draws (:func:`clustered_quantile`, the
    module doc); ``False``: the i.i.d. rank. ``simultaneous`` (with a ``confidence``): every
    source's per-dimension bounds and scalars hold *together* with probability ``>=
    confidence`` (Bonferroni over the ``family`` of statements, recorded in the bounds; module
    doc), rather than each on its own.
    """
    level = _check_level(level)
    confidence = _check_confidence(confidence)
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
    n_eps, se_sd = _miss_se(a_sd > b.e_sdot, tr.episode_ids)
    _, se_s = _miss_se(a_s > b.e_s, tr.episode_ids)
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
