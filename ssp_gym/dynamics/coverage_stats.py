"""Coverage of error bounds on fresh transitions, and the tests of "coverage >= level".

:func:`~ssp_gym.dynamics.uncertainty.coverage` measures, on fresh episodes, how often a model's
errors lie inside its :class:`~ssp_gym.dynamics.uncertainty.ErrorBounds`, and returns a
:class:`Coverage`. An empirical coverage a little under the stated ``level`` is what a coverage
of exactly ``level`` gives about half of the time, so this module tests the statement instead:
the exact binomial p-value (:func:`coverage_p_value`, transitions as independent draws), the
cluster-robust one (:func:`clustered_p_value`, episodes as the independent draws, as
:mod:`ssp_gym.dynamics.conformal` explains), per statement (:meth:`Coverage.below_level`) or
for all of a model's statements at a family-wise rate (:func:`holm_below_level`, Holm's
step-down procedure).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ssp_gym.dynamics.conformal import check_level, cluster_se

__all__ = [
    "Coverage",
    "clustered_p_value",
    "coverage_p_value",
    "holm_below_level",
]


@dataclass(frozen=True)
class Coverage:
    """Fraction of (fresh) transitions whose errors lie inside given
    :class:`~ssp_gym.dynamics.uncertainty.ErrorBounds`
    (:func:`~ssp_gym.dynamics.uncertainty.coverage` measures it).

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
    # (here, not at the top: start-up time, scipy.stats loads on first use)
    from scipy.stats import binom

    level = check_level(level)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    misses = int(round((1.0 - float(covered)) * n))
    return float(binom.sf(misses - 1, n, 1.0 - level)) if misses > 0 else 1.0


def clustered_p_value(covered: float, se: float, n_episodes: int, level: float) -> float:
    """p-value of "the coverage is >= ``level``" given the covered fraction of fresh
    transitions from ``n_episodes`` episodes and the cluster-robust standard error ``se`` of
    its miss rate (:func:`~ssp_gym.dynamics.uncertainty.coverage` computes both): one-sided,
    Student t with ``n_episodes - 1`` degrees of freedom on ``(miss rate - (1 - level)) / se``.
    The episodes are the independent draws (their transitions are correlated:
    :mod:`ssp_gym.dynamics.conformal`); a large-sample test. ``se == 0`` (no misses, or the
    same miss rate in every episode) gives 1 when the miss rate is within ``1 - level`` and 0
    otherwise."""
    # (here, not at the top: start-up time, scipy.stats loads on first use)
    from scipy.stats import t as student_t

    level = check_level(level)
    if n_episodes < 2:
        raise ValueError(f"n_episodes must be >= 2, got {n_episodes}")
    excess = (1.0 - float(covered)) - (1.0 - level)
    if not se > 0.0:
        return 1.0 if excess <= 1e-12 else 0.0
    return float(student_t.sf(excess / float(se), n_episodes - 1))


def holm_below_level(coverages: Mapping[str, Coverage], level: float,
                     alpha: float = 0.05) -> dict[str, list[str]]:
    """Per source, the dimensions (``"sdot[i]"``, ``"s[i]"``) whose coverage is significantly
    below ``level`` when *all* the statements of ``coverages`` (``{source: Coverage}``, e.g. one
    model's fresh sets) are tested together at the family-wise error rate ``alpha``: Holm's
    step-down procedure on the p-values of :meth:`Coverage.p_values` (the ``m`` p-values
    sorted, the ``j``-th smallest compared with ``alpha / (m - j + 1)``, stopping at the first
    that is not below). A model meeting ``level`` in every statement is flagged anywhere with
    probability ``<= alpha``; :meth:`Coverage.below_level` tests each statement alone."""
    level = check_level(level)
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


def miss_se(missed: np.ndarray, ids: np.ndarray) -> tuple[int, np.ndarray]:
    """The number of episodes and, per column of ``missed (N, d)`` (bool), the cluster-robust
    standard error of the miss rate with the episodes ``ids (N,)`` as clusters."""
    _, g = np.unique(ids, return_inverse=True)
    n_groups = int(g.max()) + 1 if g.size else 0
    if n_groups < 2:
        return n_groups, np.zeros(missed.shape[1])
    sizes = np.bincount(g, minlength=n_groups).astype(np.float64)
    per = np.zeros((n_groups, missed.shape[1]))
    np.add.at(per, g, missed.astype(np.float64))
    return n_groups, cluster_se(per, sizes)
