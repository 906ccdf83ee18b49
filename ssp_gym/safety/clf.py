"""CLF-QP reference path follower (the paper's "CLF-based policy").

``V(s) = ||c (s - s_des)||^2`` over the tracked state entries. The paper's step is

    min_a ||a||^2   s.t.   L_f V + L_g V a + beta V <= 0,

one linear row and no action box. How the box ``a_low <= a <= a_high`` enters is ``saturation``:

* ``"clip"`` (default, the paper's): the row's min-norm solution in closed form,
  ``a = min(u, 0) n`` with ``n = L_g V / ||L_g V||`` and ``u = -(L_f V + beta V) / ||L_g V||``,
  clipped to the box (what the env does to any action). Far from the waypoint the action is the
  unboxed one clipped per entry, so an entry whose error is small stays small: the follower heads
  for the waypoint and settles on it smoothly. ``sigma`` reports how much of the requested decay
  the clipped action misses.
* ``"scale"``: the same min-norm action ``min(u, 0) n`` shrunk along its own direction until it
  fits the box (``a / max(1, max_i a_i / bound_i)``), as the scripted experts saturate. Where
  ``g`` is close to a multiple of the identity (the PSM's position model) ``n`` points at the
  waypoint, so the tool moves along the straight line to it. ``"clip"`` clips entry by entry
  instead: far from the waypoint every large entry saturates, the tool first heads diagonally
  and leaves the straight route by up to half the waypoint's distance, which matters where
  another instrument works beside it (the two-arm tasks). ``sigma`` as for ``"clip"``.
* ``"qp"``: the box inside the QP, with a feasibility slack,

      min_a ||a||^2 + sigma^2 + rho sigma  s.t. (L_f V + L_g V a + beta V) / ||L_g V|| <= sigma,
                                               sigma >= 0,  a_low <= a <= a_high,

  solved with one persistent proxsuite QP (dense, box constraints, warm-started). The linear
  term makes it an *exact* penalty: the row is normalised, so its multiplier is at most the
  largest action norm in the box, and with ``rho = slack_weight`` above that (checked in the
  constructor) ``sigma = 0`` whenever the condition can be met, and the action is then the
  paper's min-norm one. When the box cannot deliver the rate the exact penalty maximises the
  decrease instead: every entry saturates to a box corner, and near a waypoint the action flips
  between corners (bang-bang). Under a safety filter those flips can hold the tool at a zone
  (the ablation profile ``clf_qp`` in ``benchmarks/RESULTS.md`` compares the two).

Waypoint rule (paper): start at the reference point closest to the state; track ``s*_i`` and move
on to ``s*_{i+1}`` once ``||s - s*_i||^2 < Delta`` (the last point is held).

>>> import numpy as np
>>> from ssp_gym.safety import CLFPathFollower
>>> from ssp_gym.safety.systems import SingleIntegrator
>>> path = np.linspace([0.0, 0.0, 0.0], [0.01, 0.0, 0.0], 11)
>>> clf = CLFPathFollower(path, -np.ones(3), np.ones(3), beta=15.0, delta=1e-6)
>>> res = clf.act(np.zeros(3), SingleIntegrator(3))
>>> res.index, bool(res.action[0] > 0)
(1, True)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ssp_gym.safety.protocols import ControlAffine
from ssp_gym.safety.qp import INF, MAX_ITER, SLACK_CAP, PersistentQP, check_box, status_name

__all__ = ["CLFPathFollower", "CLFResult", "SATURATION_MODES"]

#: Absolute tolerance of the CLF-QP (``saturation="qp"``); its row is normalised.
CLF_EPS_ABS = 1e-10
#: How the action box enters the CLF step (see the module docstring).
SATURATION_MODES = ("clip", "scale", "qp")


@dataclass
class CLFResult:
    """One CLF step: ``action``, tracked waypoint ``index`` and ``target``, ``V``, slack
    ``sigma``, proxsuite ``qp_status``."""

    action: np.ndarray
    index: int
    target: np.ndarray
    V: float
    sigma: float
    qp_status: str


class CLFPathFollower:
    """Track a reference path with a CLF-QP.

    Parameters
    ----------
    path:
        Reference points ``(M, k)`` in the coordinates ``state_indices``.
    action_low, action_high:
        Action box ``(m,)``.
    beta:
        Decay rate of ``V`` (1/s), paper: ~15.
    c:
        Scale of ``V`` (scalar or per-dimension ``(k,)``).
    delta:
        Waypoint threshold ``Delta`` on ``||s - s*_i||^2`` (units of the state squared).
    state_indices:
        Which state entries are tracked (default: the first ``k``).
    slack_weight:
        ``rho``, the exact-penalty weight of the feasibility slack of ``saturation="qp"`` (must
        exceed ``2 * ||max(|a_low|, |a_high|)||``; much larger values, ~1e4, upset proxsuite's
        scaling and infeasibility test).
    saturation:
        ``"clip"`` (the paper's unboxed min-norm action, clipped to the box), ``"scale"`` (the
        same action scaled into the box along its direction) or ``"qp"`` (the box inside the
        QP); see the module docstring.
    """

    def __init__(
        self,
        path: np.ndarray,
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
        *,
        beta: float = 15.0,
        c: float | np.ndarray = 1.0,
        delta: float = 1e-6,
        state_indices: Sequence[int] | None = None,
        slack_weight: float = 100.0,
        saturation: str = "clip",
    ):
        p = np.asarray(path, dtype=float)
        if p.ndim != 2 or p.shape[0] == 0 or not np.all(np.isfinite(p)):
            raise ValueError(f"path must be a finite (M, k) array, got shape {p.shape}")
        self.path = p
        k = p.shape[1]
        self.idx = np.arange(k) if state_indices is None else np.asarray(state_indices, dtype=int)
        if self.idx.shape != (k,):
            raise ValueError(f"state_indices must have {k} entries (the path's width)")
        self.low, self.high = check_box(action_low, action_high)
        self.m = self.low.size
        if not beta > 0 or not delta > 0:
            raise ValueError("beta and delta must be positive")
        self.beta = float(beta)
        self.delta = float(delta)
        if saturation not in SATURATION_MODES:
            raise ValueError(
                f"saturation must be one of {SATURATION_MODES}, got {saturation!r}"
            )
        self.saturation = saturation
        if saturation == "scale" and (np.any(self.low > 0.0) or np.any(self.high < 0.0)):
            raise ValueError("saturation='scale' shrinks the action towards zero: the action box "
                             f"must contain it, got low {self.low} and high {self.high}")
        cv = np.broadcast_to(np.asarray(c, dtype=float), (k,)).copy()
        if np.any(cv <= 0) or not np.all(np.isfinite(cv)):
            raise ValueError(f"c must be positive, got {c}")
        self.c2 = cv**2
        self.index: int | None = None
        m = self.m
        a_bar = np.maximum(np.abs(self.low), np.abs(self.high))
        if not slack_weight > 2.0 * np.linalg.norm(a_bar):
            raise ValueError(
                f"slack_weight must exceed 2 * max action norm = {2 * np.linalg.norm(a_bar)}"
            )
        self._c = np.zeros((1, m + 1))
        self._c[0, m] = -1.0
        self._u = np.zeros(1)
        self._l = np.full(1, -INF)
        # the QP is only solved with saturation="qp" (clip has a closed form): built on demand
        self._qp_solver: PersistentQP | None = None
        self._g = np.zeros(m + 1)
        self._g[m] = float(slack_weight)

    @property
    def _qp(self) -> PersistentQP:
        """The persistent proxsuite QP of ``saturation="qp"`` (made at first use)."""
        if self._qp_solver is None:
            m = self.m
            self._qp_solver = PersistentQP(
                m + 1,
                1,
                2.0 * np.eye(m + 1),  # proxsuite minimises x^T H x / 2 + g^T x
                np.concatenate([self.low, [0.0]]),
                np.concatenate([self.high, [SLACK_CAP]]),
                CLF_EPS_ABS,
                MAX_ITER,
            )
        return self._qp_solver

    def reset(self, s: np.ndarray | None = None) -> None:
        """Forget the progress; the next step starts at the waypoint nearest to ``s``."""
        self.index = None
        if s is not None:
            self.index = self._nearest(np.asarray(s, dtype=float))

    def _nearest(self, s: np.ndarray) -> int:
        d = np.sum((self.path - s[self.idx]) ** 2, axis=1)
        return int(np.argmin(d))

    def act(self, s: np.ndarray, model: ControlAffine) -> CLFResult:
        """One CLF-QP step at state ``s`` for a control-affine ``model``."""
        f, g = model.fg(np.asarray(s, dtype=float))
        return self.act_arrays(s, f, g)

    def act_arrays(self, s: np.ndarray, f: np.ndarray, g: np.ndarray) -> CLFResult:
        """One CLF-QP step with the dynamics as arrays ``f (n,)``, ``g (n, m)``."""
        s = np.asarray(s, dtype=float)
        if s.ndim != 1 or not np.all(np.isfinite(s)):
            raise ValueError(f"state must be a finite (n,) array, got shape {s.shape}")
        if f.shape != s.shape or g.shape != (s.shape[0], self.m):
            raise ValueError(f"f must be {s.shape} and g {(s.shape[0], self.m)}")
        if self.index is None:
            self.index = self._nearest(s)
        x = s[self.idx]
        last = self.path.shape[0] - 1
        while self.index < last and np.sum((x - self.path[self.index]) ** 2) < self.delta:
            self.index += 1
        target = self.path[self.index]
        e = x - target
        V = float(np.sum(self.c2 * e * e))
        dV = 2.0 * self.c2 * e  # dV/dx on the tracked entries
        LfV = float(dV @ f[self.idx])
        LgV = dV @ g[self.idx]
        nrm = max(float(np.linalg.norm(LgV)), 1e-12)
        n = LgV / nrm
        u = (-LfV - self.beta * V) / nrm
        if self.saturation != "qp":
            # the paper's problem has one row and no box: its solution is min(u, 0) n in closed
            # form; the box then clips it (what the env does to any action) or scales it
            a = min(u, 0.0) * n
            if self.saturation == "clip":
                a = np.clip(a, self.low, self.high)
            else:
                bound = np.where(a > 0.0, self.high, -self.low)  # >= 0: the box holds 0
                with np.errstate(divide="ignore"):  # (a bound of 0: no move that way at all)
                    peak = float(np.max(np.divide(np.abs(a), bound, out=np.zeros_like(a),
                                                  where=a != 0.0)))
                if peak > 1.0:
                    a = a / peak
            sigma = max(float(n @ a) - u, 0.0)
            return CLFResult(a, self.index, target.copy(), V, sigma, "closed_form")
        self._c[0, : self.m] = n
        self._u[0] = u
        self._qp.run(self._g, self._c, self._u, self._l)
        if self._qp.ok:
            sol = self._qp.results.x
            a = np.clip(sol[: self.m], self.low, self.high)
            return CLFResult(
                a, self.index, target.copy(), V, float(max(sol[self.m], 0.0)), status_name(self._qp)
            )
        # proxsuite can report this always-feasible problem (the slack is unbounded enough)
        # infeasible, even solved cold; its x is then meaningless (a zero action that stalls the
        # follower). Solve it exactly through its one-dimensional dual instead.
        a, sigma = self._dual_solution(self._c[0, : self.m], float(self._u[0]))
        return CLFResult(a, self.index, target.copy(), V, sigma, "dual_bisection")

    def _dual_solution(self, n: np.ndarray, u: float) -> tuple[np.ndarray, float]:
        """Exact solution of ``min |a|^2 + sigma^2 + rho sigma`` s.t. ``n.a - sigma <= u``,
        ``sigma >= 0``, the action box: for the multiplier ``lam >= 0`` the minimiser is
        ``a = clip(-lam n / 2)``, ``sigma = max(0, (lam - rho) / 2)``, and the row's value
        ``n.a - sigma`` falls monotonically in ``lam``; bisection finds where it meets ``u``."""
        rho = float(self._g[self.m])

        def primal(lam: float) -> tuple[np.ndarray, float]:
            return np.clip(-0.5 * lam * n, self.low, self.high), max(0.0, 0.5 * (lam - rho))

        def row(lam: float) -> float:
            a, sig = primal(lam)
            return float(n @ a) - sig

        if row(0.0) <= u:  # the zero action already meets the condition
            return primal(0.0)
        lo, hi = 0.0, 1.0
        while row(hi) > u:
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if row(mid) > u:
                lo = mid
            else:
                hi = mid
        return primal(hi)
