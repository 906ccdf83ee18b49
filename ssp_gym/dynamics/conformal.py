"""Split-conformal ranks and quantiles: how the error bounds are calibrated, and what that gives.

The bounds of :mod:`ssp_gym.dynamics.uncertainty`
(:class:`~ssp_gym.dynamics.uncertainty.ErrorBounds`) are quantiles of the absolute prediction errors
of transitions the model was not fitted on. This module holds the statistics: the conformal rank
(:func:`conformal_rank`, marginal or training-conditional), the quantile of a score array
(:func:`conformal_quantile`), the cluster-robust one for scores that come in correlated episodes
(:func:`clustered_quantile`), the Bonferroni split of a simultaneous bound
(:func:`statement_confidence`) and the smallest calibration set (:func:`min_calibration_size`). What
they guarantee, and what not:

**Calibration (``method="conformal"``,
:func:`~ssp_gym.dynamics.uncertainty.calibrate_bounds`).** Split conformal prediction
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

**Episodes, not transitions, are the independent draws.** The misses of a bound cluster in a few
episodes (a random walk that ends up pressing the tool onto the table contributes a dozen large
errors), so ``n_cal`` transitions from ``J`` episodes carry far less information about the tail than
``n_cal`` independent ones, and the training-conditional rank above, which assumes independence, is
too low: its coverage falls short of ``level`` more often than ``1 - confidence``. The remedy is
many calibration *episodes* (``ssp-gym make-pretrained dynamics`` uses 1000 per behaviour) and a
rank that counts them. With ``confidence`` and episode ids (:func:`clustered_quantile`, the default
of :func:`~ssp_gym.dynamics.uncertainty.calibrate_bounds`), the bound is the smallest score ``q``
that the i.i.d. rule allows *and* whose miss rate on the calibration set stays below ``1 - level``
by the one-sided ``confidence`` quantile of its cluster-robust standard error (the ratio
estimator's, with the episodes as clusters, Student t with ``J - 1`` degrees of freedom). This is a
large-sample (central-limit) statement over episodes, not a finite-sample one; it needs a few dozen
episodes to mean much, and with one transition per episode it is the normal approximation of the
binomial rule.

**All dimensions and sources at once.** A ``confidence`` holds for *each* (source, dimension)
statement on its own, so over many of them some are expected to fall short: with 95 % per statement
and 60 statements (5 sources x 6 dimensions x ``e_sdot`` and ``e_s``), up to about three bounds are
expected to cover less than ``level``. ``simultaneous=True``
(:func:`~ssp_gym.dynamics.uncertainty.calibrate_bounds`; the default of ``ssp-gym make-pretrained
dynamics``) splits ``1 - confidence`` over the model's ``family`` of statements (Bonferroni: every
source's ``e_sdot`` and ``e_s`` per dimension and the two scalars), so that *every* bound of every
source covers at least ``level`` at once with probability ``>= confidence``. It raises the
per-statement confidence (0.95 over 70 statements: 0.99929) and so the bounds a little
(GauzeRetrieve's full-pose model on its 1000 random-action calibration episodes: 1.007x to 1.035x).
The fresh-data check is multiple too: :func:`~ssp_gym.dynamics.coverage_stats.holm_below_level`
tests all of a model's statements together at a family-wise ``alpha`` (Holm's step-down procedure),
where :meth:`Coverage.below_level <ssp_gym.dynamics.coverage_stats.Coverage.below_level>` tests each
one at ``alpha`` and so flags about ``alpha`` of the statements of a model that meets its level
exactly.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "clustered_quantile",
    "conformal_quantile",
    "conformal_rank",
    "min_calibration_size",
    "statement_confidence",
]


def check_level(level: float) -> float:
    """``level`` as a float in ``(0, 1)``, else ``ValueError`` (a stated coverage)."""
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0.0 < level < 1.0:
        raise ValueError(f"level must be a number in (0, 1), got {level!r}")
    return float(level)


def check_confidence(confidence: float | None) -> float | None:
    """``confidence`` as ``None`` or a float in ``(0, 1)``, else ``ValueError``."""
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
    level = check_level(level)
    confidence = check_confidence(confidence)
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
    level = check_level(level)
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
    # (here, not at the top: start-up time, scipy.stats loads on first use)
    from scipy.stats import t as student_t

    level = check_level(level)
    confidence = check_confidence(confidence)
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
        se = cluster_se(misses.T, sizes)
        bad = np.nonzero(rate + crit * se > alpha + 1e-12)[0]
        i = int(bad[0]) - 1 if bad.size else n_top - 1
        out[c] = max(out[c], a[order[max(i, 0)], c])
    return out[0] if one_d else out


def statement_confidence(confidence: float, family: int) -> float:
    """The confidence per statement that makes ``family`` statements hold at once with
    probability ``>= confidence`` (Bonferroni: ``1 - (1 - confidence) / family``)."""
    c = check_confidence(confidence)
    if c is None:
        raise ValueError("statement_confidence needs a confidence")
    if isinstance(family, bool) or not isinstance(family, int) or family < 1:
        raise ValueError(f"family must be an int >= 1, got {family!r}")
    return 1.0 - (1.0 - c) / family


def cluster_se(misses: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Per column of ``misses (J, k)`` (misses per group), the cluster-robust standard error of
    the pooled miss rate (the ratio estimator's) for groups of ``sizes (J,)``, ``J >= 2``."""
    n_groups = sizes.shape[0]
    rate = misses.sum(axis=0) / sizes.sum()
    resid = misses - sizes[:, None] * rate[None, :]
    return np.sqrt((resid * resid).sum(axis=0) / (n_groups * (n_groups - 1))) / sizes.mean()
