"""Batched safety filter: N systems (a vector env) in one call, equal to N single calls.

Two backends solve the same QPs (``min ||a - a_des||^2, G a <= h, box``) for all systems:

* ``"closed_form"`` (default, the faster one, see ``benchmarks/bench_filter.py``): vectorised
  exact solutions for the common cases, proxsuite for the rest.

  1. ``a0 = clip(a_des, low, high)``. If ``a0`` meets every row it is the optimum (the box
     projection with all rows inactive satisfies the KKT conditions).
  2. Otherwise, for every row ``i``: the optimum of the problem with only row ``i`` and the box
     is ``a(mu) = clip(a_des - mu G_i, low, high)`` with ``mu >= 0`` the root of the
     non-increasing, piecewise-linear ``G_i . a(mu) = h_i`` (found exactly from its ``2m``
     breakpoints). If that candidate meets all the other rows, it is the optimum of the full QP
     (it is optimal for a relaxation and feasible; the optimum is unique).
  3. The remaining systems (two or more rows active, or infeasible) go through their own
     persistent, warm-started :class:`~ssp_gym.safety.filter.QPCascade` (proxsuite, with the
     relaxation and fallback order of :class:`~ssp_gym.safety.filter.SafetyFilter`).

* ``"proxsuite_parallel"``: one persistent ``proxsuite.proxqp.dense.BatchQP`` (box as rows,
  since ``BatchQP`` builds QPs without native box constraints), updated per system and solved with
  ``solve_in_parallel``; infeasible systems then go through the cascade.

The closed form is the default because the per-system Python ``update`` loop and thread start-up
of ``proxsuite_parallel`` cost more than it saves (``benchmarks/bench_filter.py`` measures both;
docs/performance.md).

>>> import numpy as np
>>> from ssp_gym.safety import BatchSafetyFilter, SafetyFilter, Sphere
>>> from ssp_gym.safety.systems import SingleIntegrator
>>> single = SafetyFilter([Sphere([0.0, 0.0, 0.0], 0.1)], -np.ones(3), np.ones(3))
>>> batch = BatchSafetyFilter(single, n_systems=2)
>>> s = np.array([[0.2, 0.0, 0.0], [0.0, 0.5, 0.0]])
>>> a = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
>>> res = batch.filter(s, a, SingleIntegrator(3))
>>> np.allclose(res.actions[0], single.filter(s[0], a[0], SingleIntegrator(3)).action)
True
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import proxsuite

from ssp_gym.safety.filter import SafetyFilter
from ssp_gym.safety.filter_result import FilterResult
from ssp_gym.safety.protocols import ControlAffine
from ssp_gym.safety.qp import INF, SOLVED, QPCascade, configure_settings, single_row_solution

__all__ = ["BatchSafetyFilter", "BatchFilterResult", "evaluate_batch"]


def evaluate_batch(fun, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """``fun`` (a model's ``fg`` or ``fg_jacobian``) on a batch of states ``(N, n)``; models
    whose ``fg_jacobian`` only takes one state (the protocol's minimum) are called state by
    state and the results stacked."""
    try:
        out = fun(s)
        if all(np.shape(o)[:1] == (s.shape[0],) and np.ndim(o) >= 2 for o in out):
            return tuple(np.asarray(o, dtype=float) for o in out)
    except (ValueError, IndexError):
        pass
    per_state = [fun(x) for x in s]
    return tuple(np.stack(parts) for parts in zip(*per_state))


@dataclass
class BatchFilterResult:
    """Per-system results of one batched step (arrays over the first axis ``N``).

    ``status[i]`` is ``"ok"``, ``"relaxed"`` or ``"fallback"``; ``fallback[i]`` ``None`` or the
    fallback used; ``qp_status[i]`` proxsuite's status of its last QP (``"closed_form"`` when
    none was solved); ``method[i]`` ``"closed_form"`` or ``"proxsuite"``; ``residual[i]`` the
    normalised rows' ``G a - h`` at the applied action; the other fields as in
    :class:`~ssp_gym.safety.filter.FilterResult`. ``solve_time`` is the whole call, seconds.
    """

    actions: np.ndarray
    nominal: np.ndarray
    status: np.ndarray
    fallback: list[str | None]
    qp_status: list[str]
    method: np.ndarray
    intervened: np.ndarray
    solve_time: float
    barrier_values: np.ndarray
    active: np.ndarray
    slack: np.ndarray
    max_violation: np.ndarray
    residual: np.ndarray | None = None


class BatchSafetyFilter:
    """Filter ``n_systems`` actions at once with the configuration of ``single``.

    Parameters
    ----------
    single:
        A :class:`~ssp_gym.safety.filter.SafetyFilter` giving barriers, gains and uncertainty.
    n_systems:
        Number of systems ``N`` (each keeps its own warm-started QP).
    backend:
        ``"closed_form"`` or ``"proxsuite_parallel"`` (module docstring).
    num_threads:
        Threads for ``solve_in_parallel`` (default: all).
    """

    def __init__(
        self,
        single: SafetyFilter,
        n_systems: int,
        backend: str = "closed_form",
        num_threads: int | None = None,
    ):
        if n_systems < 1:
            raise ValueError(f"n_systems must be >= 1, got {n_systems}")
        if backend not in ("closed_form", "proxsuite_parallel"):
            raise ValueError(
                f"backend must be 'closed_form' or 'proxsuite_parallel', got {backend!r}"
            )
        self.single = single
        self.n = n_systems
        self.backend = backend
        self.num_threads = num_threads
        self.m = single.m
        self.r = len(single.barriers)
        self.low, self.high = single.low, single.high
        self.tol = single.tol
        self._cascades: dict[int, QPCascade] = {}
        self._batch = None
        #: The last call's normalised rows, barrier values and gradients (for :meth:`refilter`).
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def _cascade(self, i: int) -> QPCascade:
        c = self._cascades.get(i)
        if c is None:
            # the closed form has run already: the remaining systems go to the solver
            c = self._cascades[i] = self.single.make_cascade(solver="proxsuite")
        return c

    # ------------------------------------------------------------------------------------------
    def filter(self, s: np.ndarray, a_des: np.ndarray, model: ControlAffine) -> BatchFilterResult:
        """Filter ``a_des (N, m)`` at states ``s (N, n)``; ``model`` must accept batches."""
        s = np.asarray(s, dtype=float)
        if s.ndim != 2:
            raise ValueError(f"states must have shape (N, n), got {s.shape}")
        if self.single.needs_jacobian:
            return self.filter_arrays(s, a_des, *evaluate_batch(model.fg_jacobian, s))
        return self.filter_arrays(s, a_des, *evaluate_batch(model.fg, s))

    def filter_arrays(
        self,
        s: np.ndarray,
        a_des: np.ndarray,
        f: np.ndarray,
        g: np.ndarray,
        df: np.ndarray | None = None,
        dg: np.ndarray | None = None,
        *,
        e_sdot: np.ndarray | None = None,
        e_s: np.ndarray | None = None,
        gain_max: np.ndarray | None = None,
    ) -> BatchFilterResult:
        """Batched :meth:`SafetyFilter.filter_arrays` (every array gets a leading ``N`` axis).

        ``e_sdot``, ``e_s`` ``(N, n)`` and ``gain_max`` ``(N,)``: each system's own error
        bounds and actuator gain (a vector env whose sub-envs adapt them separately); ``None``:
        the single filter's for all."""
        t0 = time.perf_counter()
        self._last = None
        s, a_des, f, g, df, dg = self.single.check_inputs(s, a_des, f, g, df, dg, batch=True)
        if s.shape[0] != self.n:
            raise ValueError(f"expected {self.n} systems, got {s.shape[0]}")
        for name, value, shape in (("e_sdot", e_sdot, s.shape), ("e_s", e_s, s.shape),
                                   ("gain_max", gain_max, (self.n,))):
            if value is not None and np.shape(value) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {np.shape(value)}")
        gm, h, b, grad = self.single.batch_rows(s, f, g, df, dg, e_sdot=e_sdot, e_s=e_s,
                                                gain_max=gain_max)
        norm = np.sqrt(np.einsum("nij,nij->ni", gm, gm))
        np.maximum(norm, 1e-9, out=norm)
        gn = gm / norm[:, :, None]
        hn = h / norm
        self._last = (gn, hn, b, grad)
        n = self.n
        actions = np.empty((n, self.m))
        status = np.full(n, "ok", dtype=object)
        method = np.full(n, "closed_form", dtype=object)
        fallback: list[str | None] = [None] * n
        qp_status = ["closed_form"] * n
        slack = np.zeros((n, self.single.n_behavioural))
        if self.backend == "closed_form":
            done = self._closed_form(gn, hn, a_des, actions)
            todo = np.flatnonzero(~done)
        else:
            todo = self._parallel(gn, hn, a_des, actions)
            method[:] = "proxsuite"
            qp_status = ["PROXQP_SOLVED"] * n  # the batch's statuses were checked in _parallel
        for i in todo:
            a, st, fb, qps, _, sl = self._cascade(int(i)).solve(gn[i], hn[i], a_des[i])
            actions[i] = a
            status[i] = st
            fallback[i] = fb
            qp_status[i] = qps
            slack[i] = sl
            method[i] = "proxsuite"
        resid = np.matmul(gn, actions[:, :, None])[..., 0] - hn
        rs = self.single.n_spatial
        viol = resid[:, :rs].max(axis=1) if rs else np.zeros(n)
        return BatchFilterResult(
            actions=actions,
            nominal=a_des,
            status=status,
            fallback=fallback,
            qp_status=qp_status,
            method=method,
            intervened=np.max(np.abs(actions - a_des), axis=1) > 1e-9,
            solve_time=time.perf_counter() - t0,
            barrier_values=b,
            active=resid >= -1e-7,
            slack=slack,
            max_violation=viol,
            residual=resid,
        )

    # ------------------------------------------------------------------------------------------
    def system_result(self, res: BatchFilterResult, i: int) -> FilterResult:
        """System ``i``'s part of a batched result as a single filter's
        :class:`~ssp_gym.safety.filter.FilterResult` (``solve_time``: the whole batched call)."""
        single = self.single
        return FilterResult(
            action=res.actions[i], nominal=res.nominal[i], status=res.status[i],
            fallback=res.fallback[i], qp_status=res.qp_status[i], solve_time=res.solve_time,
            iterations=0, barrier_values=res.barrier_values[i], slack=res.slack[i],
            behavioural=single.behavioural, residual=res.residual[i], action_low=single.low,
            action_high=single.high,
        )

    def refilter(self, i: int, a_des: np.ndarray) -> FilterResult:
        """System ``i``'s QP of the last :meth:`filter_arrays` call solved again for another
        nominal action (the rows do not depend on it: they are reused), as
        :meth:`SafetyFilter.refilter` does for one system: the box-clipped nominal when it meets
        every row, else the exact single-active-row solution, else system ``i``'s warm-started
        proxsuite cascade."""
        t0 = time.perf_counter()
        if self._last is None:
            raise RuntimeError("refilter() needs a previous filter_arrays() call")
        gn, hn, b, _ = self._last
        a_des = np.asarray(a_des, dtype=float)
        if a_des.shape != (self.m,) or not np.all(np.isfinite(a_des)):
            raise ValueError(f"a_des must be a finite ({self.m},) array, got {a_des!r}")
        g_i, h_i = gn[i], hn[i]
        a0 = np.minimum(np.maximum(a_des, self.low), self.high)
        viol0 = g_i @ a0 - h_i
        single = self.single
        slack = np.zeros(single.n_behavioural)
        if viol0.max() <= 0.0:
            a, status, fb, qps = a0, "ok", None, "closed_form"
        else:
            a1 = single_row_solution(g_i, h_i, a_des, self.low, self.high, viol0)
            if a1 is not None:
                a, status, fb, qps = a1, "ok", None, "closed_form"
            else:
                a, status, fb, qps, _, slack = self._cascade(int(i)).solve(g_i, h_i, a_des, a0,
                                                                            viol0)
        return FilterResult(
            action=a, nominal=a_des, status=status, fallback=fb, qp_status=qps,
            solve_time=time.perf_counter() - t0, iterations=0, barrier_values=b[i], slack=slack,
            behavioural=single.behavioural, residual=g_i @ a - h_i, action_low=single.low,
            action_high=single.high,
        )

    def last_gradients(self, i: int) -> np.ndarray:
        """``grad b`` ``(r, n)`` of system ``i``'s rows at its state of the last
        :meth:`filter_arrays` call (a copy)."""
        if self._last is None:
            raise RuntimeError("last_gradients() needs a previous filter_arrays() call")
        return self._last[3][i].copy()

    # ------------------------------------------------------------------------------------------
    def _closed_form(
        self, gn: np.ndarray, hn: np.ndarray, a_des: np.ndarray, out: np.ndarray
    ) -> np.ndarray:
        """Fill ``out`` where the optimum has at most one active row; return that mask."""
        low, high = self.low, self.high
        a0 = np.clip(a_des, low, high)
        viol0 = np.matmul(gn, a0[:, :, None])[..., 0] - hn  # (N, r)
        done = np.all(viol0 <= 0.0, axis=1)  # as the single filter's pre-check
        out[done] = a0[done]
        rest = np.flatnonzero(~done)
        if rest.size == 0:
            return done
        G = gn[rest]  # (K, r, m)
        H = hn[rest]
        A = a_des[rest][:, None, :]  # (K, 1, m)
        with np.errstate(divide="ignore", invalid="ignore"):
            mu_lo = (A - low) / G
            mu_hi = (A - high) / G
        bps = np.concatenate([mu_lo, mu_hi], axis=2)
        bps = np.where(np.isfinite(bps) & (bps > 0), bps, 0.0)
        bps = np.sort(bps, axis=2)  # (K, r, 2m), 0 = "no breakpoint"
        # phi(mu) = G . clip(a_des - mu G) at every breakpoint
        pts = np.clip(A[:, :, None, :] - bps[..., None] * G[:, :, None, :], low, high)
        phi = np.einsum("krpm,krm->krp", pts, G)
        below = phi <= H[..., None]
        k = np.argmax(below, axis=2)  # first breakpoint with phi <= h
        reach = np.take_along_axis(below, k[..., None], axis=2)[..., 0]
        km1 = np.maximum(k - 1, 0)
        mu_a = np.take_along_axis(bps, km1[..., None], axis=2)[..., 0]
        mu_b = np.take_along_axis(bps, k[..., None], axis=2)[..., 0]
        ph_a = np.take_along_axis(phi, km1[..., None], axis=2)[..., 0]
        ph_b = np.take_along_axis(phi, k[..., None], axis=2)[..., 0]
        den = ph_a - ph_b
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(den > 1e-15, (ph_a - H) / den, 0.0)
        mu = np.where(k == 0, mu_b, mu_a + np.clip(frac, 0.0, 1.0) * (mu_b - mu_a))
        cand = np.clip(A - mu[..., None] * G, low, high)  # (K, r, m)
        cviol = np.einsum("kim,kjm->kij", cand, G) - H[:, None, :]  # (K, cand, row)
        # exact arithmetic gives cviol <= 0 for the tight row; 1e-9 only absorbs rounding
        ok = reach & np.all(cviol <= 1e-9, axis=2)
        cost = np.where(ok, np.sum((cand - A) ** 2, axis=2), np.inf)
        best = np.argmin(cost, axis=1)
        found = np.isfinite(cost[np.arange(rest.size), best])
        idx = rest[found]
        out[idx] = cand[np.flatnonzero(found), best[found]]
        done[idx] = True
        return done

    def _parallel(
        self, gn: np.ndarray, hn: np.ndarray, a_des: np.ndarray, out: np.ndarray
    ) -> np.ndarray:
        """Solve all hard QPs with ``BatchQP``/``solve_in_parallel``; return the unsolved."""
        m, r = self.m, self.r
        dense = proxsuite.proxqp.dense
        if self._batch is None:
            self._batch = dense.BatchQP()
            self._c = np.zeros((self.n, r + m, m))
            self._c[:, r:, :] = np.eye(m)
            self._l = np.full((self.n, r + m), -INF)
            self._l[:, r:] = self.low
            self._u = np.empty((self.n, r + m))
            self._u[:, r:] = self.high
            self._fresh = True
            for _ in range(self.n):
                configure_settings(self._batch.init_qp_in_place(m, 0, r + m).settings)
        self._c[:, :r, :] = gn
        self._u[:, :r] = hn
        eye = np.eye(m)
        for i in range(self.n):
            qp = self._batch.get(i)
            if self._fresh:
                qp.init(eye, -a_des[i], None, None, self._c[i], self._l[i], self._u[i])
            else:
                qp.update(g=-a_des[i], C=self._c[i], u=self._u[i], update_preconditioner=False)
        self._fresh = False
        if self.num_threads is None:
            dense.solve_in_parallel(self._batch)
        else:
            dense.solve_in_parallel(self._batch, num_threads=self.num_threads)
        bad = []
        for i in range(self.n):
            res = self._batch.get(i).results
            x = res.x
            if res.info.status in SOLVED and np.max(gn[i] @ x - hn[i]) <= self.tol:
                out[i] = np.clip(x, self.low, self.high)
            else:
                bad.append(i)
        return np.asarray(bad, dtype=int)
