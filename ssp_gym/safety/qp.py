"""The proxsuite plumbing every QP of the safety core shares.

* :func:`configure_settings`: the solver settings, written once for every proxsuite QP here
  (single, batched and the CLF-QP): tolerances as distances in action space, the duality-gap
  test on (without it proxsuite may stop at a point with a small residual but wrong
  complementarity), warm starts from the previous result.
* :class:`PersistentQP`: one dense QP with native box constraints, set up once and then only
  updated and warm-started; set up again cold after a failed solve.
* :class:`QPCascade`: the hard / relaxed / fallback order of the CBF safety filter (see
  :mod:`ssp_gym.safety.filter`).
* :func:`single_row_solution`: the exact optimum of ``min ||a - a_des||^2`` over the box and
  the CBF rows when a single row is active (no solver call); the batched filter vectorises the
  same construction (:mod:`ssp_gym.safety.batch`, tested equal).
* :func:`status_name`: proxsuite's status as a short string for ``info["safety"]``.
"""

from __future__ import annotations

import numpy as np
import proxsuite

__all__ = [
    "FALLBACKS",
    "INF",
    "SOLVERS",
    "SOLVED",
    "PersistentQP",
    "QPCascade",
    "check_box",
    "configure_settings",
    "row_root",
    "single_row_solution",
    "status_name",
]

#: What proxsuite takes as "no bound" for a constraint row.
INF = 1e20
#: Absolute tolerance of the safety filter's QPs (normalised rows: a distance in action space).
EPS_ABS = 1e-9
#: Iteration cap of every QP.
MAX_ITER = 1000
#: The upper bound given to slack variables that are mathematically unbounded: finite bounds keep
#: proxsuite's infeasibility test away from a free variable.
SLACK_CAP = 1e6
_DENSE = proxsuite.proxqp.dense
_WARM = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
_COLD = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
#: The braking fallbacks of :class:`QPCascade` (see :mod:`ssp_gym.safety.filter`).
FALLBACKS = ("max_margin", "zero")
#: ``"proxsuite"``: every QP goes to the solver; ``"auto"``: try :func:`single_row_solution` first.
SOLVERS = ("proxsuite", "auto")
#: Default weight ``w`` of the exact (L1) penalty on the behavioural slacks.
DEFAULT_SLACK_WEIGHT = 100.0
#: Feasibility tolerance on the normalised rows when a solver's answer is accepted.
FEASIBILITY_TOL = 1e-6
#: Weight of ``||a - a_des||^2`` next to the worst violation ``t^2`` in the max-margin fallback:
#: small, so it only picks among the actions that minimise the violation.
BRAKE_NOMINAL_WEIGHT = 1e-6
#: proxsuite statuses whose ``x`` is accepted (after a feasibility check).
SOLVED = (
    proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED,
    proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE,
)


def configure_settings(
    settings: proxsuite.proxqp.Settings, eps_abs: float = EPS_ABS, max_iter: int = MAX_ITER
) -> None:
    """Write the settings every QP of the safety core uses into a proxsuite ``settings``."""
    settings.eps_abs = eps_abs
    settings.eps_rel = 0.0
    # without the duality-gap test proxsuite may stop at a point with a small residual but wrong
    # complementarity (far from the closed-form optimum)
    settings.check_duality_gap = True
    settings.eps_duality_gap_abs = EPS_ABS
    settings.eps_duality_gap_rel = 0.0
    settings.max_iter = max_iter
    settings.verbose = False
    settings.initial_guess = _WARM


def check_box(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(low, dtype=float).reshape(-1)
    hi = np.asarray(high, dtype=float).reshape(-1)
    if lo.shape != hi.shape or lo.size == 0:
        raise ValueError(
            f"action_low and action_high must have the same shape, {lo.shape} vs {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        raise ValueError("action bounds must be finite with action_low <= action_high")
    return lo, hi


def single_row_solution(
    gn: np.ndarray,
    hn: np.ndarray,
    a_des: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    viol0: np.ndarray,
) -> np.ndarray | None:
    """The QP's exact optimum when it has a single active row, else ``None``.

    For each row ``i`` violated by the clipped nominal action, the optimum of ``min ||a -
    a_des||^2`` s.t. row ``i`` and the box is ``a(mu) = clip(a_des - mu G_i)`` with ``mu >= 0``
    the root of the non-increasing, piecewise-linear ``G_i . a(mu) = h_i`` (exact, from its
    breakpoints). If that point meets every other row (to 1e-9) it is the optimum of the full
    QP (optimal for a relaxation and feasible). The batched filter vectorises the same
    construction; here it runs in Python floats (the action has a handful of entries, so numpy
    calls would dominate).
    """
    ad, lo, hi = a_des.tolist(), low.tolist(), high.tolist()
    hl = None
    for i, v in enumerate(viol0.tolist()):
        if not v > 0.0:
            continue
        if hl is None:
            hl = hn.tolist()
        gi = gn[i].tolist()
        mu = row_root(gi, hl[i], ad, lo, hi)
        if mu is None:
            continue  # row i alone cannot be met inside the box
        cand = np.array([min(max(aj - mu * gj, lj), uj) for gj, aj, lj, uj in zip(gi, ad, lo, hi)])
        if (gn @ cand - hn).max() <= 1e-9:
            return cand
    return None


def row_root(
    gi: list[float], h: float, ad: list[float], lo: list[float], hi: list[float]
) -> float | None:
    """The smallest ``mu >= 0`` with ``phi(mu) = gi . clip(ad - mu gi, lo, hi) <= h``.

    ``phi`` is non-increasing and piecewise linear: coordinate ``j`` moves freely (slope
    ``-gi_j^2``) between the ``mu`` where it leaves one bound and the ``mu`` where it reaches the
    other. Walks those breakpoints in order; ``None`` when ``phi`` stays above ``h``.
    """
    phi = 0.0
    slope = 0.0
    events: list[tuple[float, float]] = []
    for gj, aj, lj, uj in zip(gi, ad, lo, hi):
        phi += gj * min(max(aj, lj), uj)
        if gj == 0.0:
            continue
        t_lo = (aj - lj) / gj  # where a_j(mu) = lj
        t_hi = (aj - uj) / gj  # where a_j(mu) = uj
        enter, leave = (t_hi, t_lo) if gj > 0.0 else (t_lo, t_hi)
        if leave <= 0.0:
            continue  # at the far bound for every mu >= 0
        g2 = gj * gj
        if enter <= 0.0:
            slope -= g2
        else:
            events.append((enter, -g2))
        events.append((leave, g2))
    if phi <= h:
        return 0.0
    events.sort()
    mu = 0.0
    for t, ds in events:
        nxt = phi + slope * (t - mu)
        if nxt <= h:
            return mu + (phi - h) / -slope  # slope < 0 here: phi fell from above h to <= h
        phi, mu = nxt, t
        slope += ds
    return None


def _strict_infeasibility(qp: PersistentQP, tol: float) -> None:
    """Let ``qp`` declare its rows infeasible only at the feasibility tolerance ``tol`` the
    cascade accepts answers at. proxsuite's default (1e-4 on its certificate) is loose for these
    normalised rows: it called problems infeasible whose feasible set is thin but real, and the
    cascade then braked on a feasible QP; a truly infeasible one is still declared within a
    few more iterations."""
    qp.qp.settings.eps_primal_inf = tol


class QPCascade:
    """The hard / relaxed / fallback QPs of one filter, each a persistent proxsuite object.

    ``solve(G, h, a_des)`` takes raw rows (spatial first, then behavioural) and returns
    ``(action, status, fallback, qp_status, iterations, slack)``. Used by :class:`SafetyFilter`
    and, for the systems the closed form cannot settle, by the batched filter.
    """

    def __init__(
        self,
        n_action: int,
        n_spatial: int,
        n_behavioural: int,
        low: np.ndarray,
        high: np.ndarray,
        *,
        slack_weight: float = DEFAULT_SLACK_WEIGHT,
        fallback: str = "max_margin",
        eps_abs: float = EPS_ABS,
        max_iter: int = MAX_ITER,
        tol: float = FEASIBILITY_TOL,
        solver: str = "proxsuite",
    ):
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self.solver = solver
        self.m, self.rs, self.rb = n_action, n_spatial, n_behavioural
        self.r = n_spatial + n_behavioural
        self.low, self.high = low, high
        self.slack_weight = float(slack_weight)
        self.fallback = fallback
        self.tol = tol
        m, r = self.m, self.r
        self._q = np.zeros(m)
        self._lrow = np.full(r, -INF)
        self.hard = PersistentQP(m, r, np.eye(m), low, high, eps_abs, max_iter)
        _strict_infeasibility(self.hard, tol)
        self.relax = None
        if self.rb > 0:
            hm = np.eye(m + self.rb)
            lo = np.concatenate([low, np.zeros(self.rb)])
            hi = np.concatenate([high, np.full(self.rb, SLACK_CAP)])
            self.relax = PersistentQP(m + self.rb, r, hm, lo, hi, eps_abs, max_iter)
            _strict_infeasibility(self.relax, tol)
            self._c_relax = np.zeros((r, m + self.rb))
            self._c_relax[self.rs :, m:] = -np.eye(self.rb)
            self._q_relax = np.zeros(m + self.rb)
            self._q_relax[m:] = self.slack_weight
        self.brake = None
        if self.rs > 0:
            hm = BRAKE_NOMINAL_WEIGHT * np.eye(m + 1)
            hm[m, m] = 1.0
            # t >= 0: the fallback only runs when the spatial rows are infeasible (t* > 0);
            # finite bounds keep proxsuite's infeasibility test away from a free variable
            lo = np.concatenate([low, [0.0]])
            hi = np.concatenate([high, [SLACK_CAP]])
            self.brake = PersistentQP(m + 1, self.rs, hm, lo, hi, eps_abs, max_iter)
            self._c_brake = np.zeros((self.rs, m + 1))
            self._c_brake[:, m] = -1.0
            self._q_brake = np.zeros(m + 1)
            self._lrow_s = np.full(self.rs, -INF)

    def solve(
        self,
        gn: np.ndarray,
        hn: np.ndarray,
        a_des: np.ndarray,
        a0: np.ndarray | None = None,
        viol0: np.ndarray | None = None,
    ) -> tuple[np.ndarray, str, str | None, str, int, np.ndarray]:
        """Solve the cascade for normalised rows ``gn (r, m)``, ``hn (r,)``.

        ``a0`` (the box-clipped ``a_des``) and ``viol0`` (``gn @ a0 - hn``) may be passed when
        the caller has computed them already.
        """
        m = self.m
        slack = np.zeros(self.rb)
        # the box projection of the nominal action, if it meets every row, *is* the optimum
        # (all rows inactive, KKT holds): no solver call needed
        if a0 is None:
            a0 = np.minimum(np.maximum(a_des, self.low), self.high)  # np.clip is slower here
        if self.r == 0:
            return a0, "ok", None, "closed_form", 0, slack
        if viol0 is None:
            viol0 = gn @ a0 - hn
        if viol0.max() <= 0.0:
            return a0, "ok", None, "closed_form", 0, slack
        if self.solver == "auto":
            a1 = single_row_solution(gn, hn, a_des, self.low, self.high, viol0)
            if a1 is not None:
                return a1, "ok", None, "closed_form", 0, slack
        np.negative(a_des, out=self._q)
        qp = self.hard
        qp.run(self._q, gn, hn, self._lrow)
        x = qp.results.x
        if qp.results.info.status in SOLVED and (self.r == 0 or (gn @ x - hn).max() <= self.tol):
            return self._clip(x), "ok", None, status_name(qp), qp.results.info.iter, slack
        if self.solver != "auto":
            # proxsuite can report a feasible problem infeasible (even solved cold); before
            # relaxing anything, the exact single-active-row solution settles the common case
            a1 = single_row_solution(gn, hn, a_des, self.low, self.high, viol0)
            if a1 is not None:
                return a1, "ok", None, "closed_form", 0, slack
        if self.relax is not None:
            qp = self.relax
            self._c_relax[:, :m] = gn
            self._q_relax[:m] = self._q
            qp.run(self._q_relax, self._c_relax, hn, self._lrow)
            x = qp.results.x
            a = x[:m]
            if qp.results.info.status in SOLVED and (
                self.rs == 0 or (gn[: self.rs] @ a - hn[: self.rs]).max() <= self.tol
            ):
                slack = np.maximum(gn[self.rs :] @ a - hn[self.rs :], 0.0)
                return self._clip(a), "relaxed", None, status_name(qp), qp.results.info.iter, slack
        # spatial rows infeasible inside the action box: braking fallback
        if self.fallback == "zero" or self.brake is None:
            a = np.clip(np.zeros(m), self.low, self.high)
            slack = np.maximum(gn[self.rs :] @ a - hn[self.rs :], 0.0)
            return a, "fallback", "zero", status_name(qp), qp.results.info.iter, slack
        qp = self.brake
        self._c_brake[:, :m] = gn[: self.rs]
        self._q_brake[:m] = BRAKE_NOMINAL_WEIGHT * self._q
        qp.run(self._q_brake, self._c_brake, hn[: self.rs], self._lrow_s)
        a = self._clip(qp.results.x[:m])
        slack = np.maximum(gn[self.rs :] @ a - hn[self.rs :], 0.0)
        return a, "fallback", "max_margin", status_name(qp), qp.results.info.iter, slack

    def _clip(self, x: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(x[: self.m], self.low), self.high)


class PersistentQP:
    """One proxsuite dense QP with box constraints, initialised once, then only updated."""

    def __init__(
        self,
        n: int,
        n_in: int,
        hm: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        eps_abs: float = EPS_ABS,
        max_iter: int = MAX_ITER,
    ) -> None:
        # H is diagonal in every QP of the cascade (and the CLF): proxsuite can exploit it
        qp = _DENSE.QP(n, 0, n_in, True, _DENSE.HessianType.Diagonal)
        configure_settings(qp.settings, eps_abs, max_iter)
        qp.init(
            hm,
            np.zeros(n),
            None,
            None,
            np.zeros((n_in, n)),
            np.full(n_in, -INF),
            np.zeros(n_in),
            lo,
            hi,
        )
        self.qp = qp
        self.results = qp.results
        self.fresh = True
        self.ok = True
        self.hm, self.lo, self.hi = hm, lo, hi

    def run(self, q: np.ndarray, c: np.ndarray, u: np.ndarray, lrow: np.ndarray) -> None:
        """Solve with linear cost ``q`` and rows ``lrow <= c x <= u`` (warm-started)."""
        if not (self.fresh or not self.ok):
            self.qp.update(g=q, C=c, u=u, update_preconditioner=False)
            self.qp.solve()  # warm start from the previous solution
            self.results = self.qp.results
            self.ok = self.results.info.status in SOLVED
            if self.ok:
                return
        # first real solve, a failed warm start (proxsuite can report a false infeasibility
        # from a stale warm start), or a previous failure (its huge multipliers would poison
        # the warm start): set the problem up from scratch and solve cold
        self.qp.settings.initial_guess = _COLD
        self.qp.init(self.hm, q, None, None, c, lrow, u, self.lo, self.hi)
        self.fresh = False
        self.qp.solve()
        self.qp.settings.initial_guess = _WARM
        self.results = self.qp.results
        self.ok = self.results.info.status in SOLVED


_STATUS_NAMES: dict = {}


def status_name(qp: PersistentQP) -> str:
    """proxsuite's status of ``qp``'s last solve, e.g. ``"PROXQP_SOLVED"``."""
    st = qp.results.info.status
    name = _STATUS_NAMES.get(st)
    if name is None:
        name = _STATUS_NAMES[st] = str(st).rsplit(".", 1)[-1]
    return name


