"""The robust CBF-QP safety filter: the minimally modified safe action.

``min ||a - a_des||^2  s.t.  G a <= h  (robust CBF rows, one per barrier),  a_low <= a <= a_high``

solved with proxsuite's dense solver with native box constraints. One QP object per problem
size lives as long as the filter and is *updated* and warm-started with the previous solution
every step; it is set up again (cold) only after a failed solve, whose multipliers would poison
the next warm start. Rows are normalised (``G_i / ||G_i||``) so solver tolerances are distances
in action space. proxsuite runs with its duality-gap test on (without it, it can stop at points
away from the optimum: :func:`ssp_gym.safety.qp.configure_settings`). When the box-clipped
nominal action already meets every row it *is* the optimum (KKT with all rows inactive), and
the solver is not called (``qp_status == "closed_form"``).

The rows (see :mod:`ssp_gym.safety.cbf`) are the robust, sampled-data CBF condition: they hold
for every state in ``[s - e_s, s + e_s]`` enlarged by the drift over one held control period
``dt``, for every model error ``|eps| <= e_sdot``. For the paper's scalar bounds, pass
``e_s = np.full(n, E_s)`` (the L1 ball of radius ``E_s`` lies inside that box) and either
``e_sdot = np.full(n, E_sdot)`` or ``dual="l1", e_sdot_l1=E_sdot``. For systems of relative
degree two (a double integrator) wrap position barriers in
:class:`~ssp_gym.safety.barriers.HighOrderBarrier`.

Infeasibility, in this order (the result reports which case happened):

1. ``"ok"``: the hard QP is feasible: its solution is returned.
2. ``"relaxed"``: the hard QP is infeasible and there are behavioural (task-space) rows: each
   behavioural row gets a non-negative slack ``sigma`` with an exact (L1) penalty
   (``min ||a - a_des||^2 / 2 + ||sigma||^2 / 2 + w sum(sigma)``, ``G_b a - sigma <= h_b``,
   ``w = slack_weight``, rows normalised so their multipliers are of the order of the action
   size); spatial rows and the action box stay hard. (A large *quadratic* weight instead,
   ~1e6, upsets proxsuite's scaling and infeasibility test.)
3. ``"fallback"``: even the spatial rows alone cannot be met within the action box. The braking
   fallback ``"max_margin"`` (default) returns the action that minimises the worst violation of
   the spatial CBF rows (``min t^2 + 1e-6 ||a - a_des||^2`` with ``G_s a - t <= h_s``): the
   action that pushes the worst spatial barrier rate as far towards safety as the actuators
   allow. ``"zero"`` returns the zero action clipped to the box (stop, for velocity-controlled
   robots). The nominal action is never returned silently.

>>> import numpy as np
>>> from ssp_gym.safety import SafetyFilter, Sphere
>>> from ssp_gym.safety.systems import SingleIntegrator
>>> model = SingleIntegrator(3)
>>> filt = SafetyFilter([Sphere([0.0, 0.0, 0.0], 0.1)], -np.ones(3), np.ones(3), gamma=10.0)
>>> res = filt.filter(np.array([0.2, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), model)
>>> res.status, res.intervened, round(float(res.action[0]), 4)  # 0.4 a >= -10 * 0.03
('ok', True, -0.75)
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from ssp_gym.safety.barriers import Barrier, Union, flatten_barriers
from ssp_gym.safety.cbf import SingleRowBuilder, gain_robust_h, robust_cbf_rows
from ssp_gym.safety.filter_result import FilterResult
from ssp_gym.safety.motion import RowMotion, update_row_motion
from ssp_gym.safety.point_eval import PointEvaluator
from ssp_gym.safety.protocols import ControlAffine
from ssp_gym.safety.qp import DEFAULT_SLACK_WEIGHT, FEASIBILITY_TOL, QPCascade, check_box
from ssp_gym.safety.settings import RowSetting

__all__ = ["SafetyFilter", "FilterResult"]



class SafetyFilter:
    """Robust CBF-QP safety filter for a control-affine system.

    Parameters
    ----------
    barriers:
        Barriers, zones or :class:`~ssp_gym.safety.barriers.Union` s (flattened; one row each).
        Spatial rows are never relaxed; behavioural ones (``barrier.behavioural``, e.g.
        :class:`~ssp_gym.safety.task_space.TaskSpaceBarrier`) are relaxed first.
    action_low, action_high:
        The action box ``(m,)``.
    gamma:
        CBF gain (1/s).
    e_sdot:
        Per-dimension bound on the model's derivative error ``(n,)`` (or ``None`` = 0).
    e_s:
        Per-dimension bound on the state error ``(n,)``: the true state lies in ``[s - e_s,
        s + e_s]``.
    dt:
        Control period of the zero-order hold (s); ``0`` = continuous-time condition only.
    curvature:
        Bound on the curvature of the robust expression over the state box (see
        :mod:`ssp_gym.safety.cbf`); ``0`` = first-order bound.
    dual:
        ``"elementwise"`` (``|grad b|^T e_sdot``, sound and tight) or ``"l1"`` (the paper's
        ``||grad b||_inf E_sdot``).
    e_sdot_l1:
        The paper's scalar ``E_sdot`` for ``dual="l1"`` (default ``sum(e_sdot)``).
    slack_weight, fallback:
        See the module docstring.
    gain_max:
        Largest actuator gain on the control term the rows must tolerate (the plant applies
        ``k g a`` for some ``k`` in ``[1, gain_max]``; :func:`~ssp_gym.safety.cbf.gain_robust_h`);
        ``1`` (default) = the model's gain.
    n_state:
        State dimension (checked on every call when given).
    tol:
        Feasibility tolerance on the normalised rows when accepting a solver's answer.
    solver:
        ``"proxsuite"`` (default): every step whose clipped nominal action violates a row is
        solved by the persistent proxsuite QP. ``"auto"``: first try the exact single-active-row
        solution (:func:`single_row_solution`, the batched filter's closed form), and call
        proxsuite only when two or more rows are active or the problem is infeasible; faster
        (see ``benchmarks/bench_filter.py``) and exact.

    Notes
    -----
    The state, action and barrier slices are all configurable, so the same filter runs on the
    6-D PSM pose with a 4-D motion action or on a point mass.

    The single-step hot path (:meth:`filter_arrays`) keeps the constants of the rows in a
    :class:`~ssp_gym.safety.cbf.SingleRowBuilder` and evaluates the barriers once per state
    with a :class:`~ssp_gym.safety.point_eval.PointEvaluator` (grouped where
    :meth:`~ssp_gym.safety.barriers.Barrier.stack` can, in Python floats where a barrier's
    ``point_floats3`` is exact). The settings ``gamma``, ``e_sdot``, ``e_s``, ``dt``,
    ``curvature``, ``dual``, ``e_sdot_l1``, ``action_bound``, ``gain_max`` and ``needs_jacobian``
    may be reassigned between steps (the cached constants are then rebuilt); assign new arrays
    rather than changing them in place. Zones that move: :meth:`set_zone_motion`.
    """

    gamma = RowSetting()
    e_sdot = RowSetting()
    e_s = RowSetting()
    dt = RowSetting()
    curvature = RowSetting()
    dual = RowSetting()
    e_sdot_l1 = RowSetting()
    needs_jacobian = RowSetting()
    action_bound = RowSetting()
    gain_max = RowSetting()

    def __init__(
        self,
        barriers: Barrier | Union | Sequence[Barrier | Union],
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
        *,
        gamma: float = 10.0,
        e_sdot: np.ndarray | Sequence[float] | None = None,
        e_s: np.ndarray | Sequence[float] | None = None,
        dt: float = 0.0,
        curvature: float = 0.0,
        dual: str = "elementwise",
        e_sdot_l1: float | None = None,
        slack_weight: float = DEFAULT_SLACK_WEIGHT,
        fallback: str = "max_margin",
        gain_max: float = 1.0,
        n_state: int | None = None,
        tol: float = FEASIBILITY_TOL,
        solver: str = "proxsuite",
    ):
        flat = flatten_barriers(barriers)
        if not flat:
            raise ValueError("give at least one barrier")
        # spatial rows first, then behavioural
        self.barriers: list[Barrier] = [b for b in flat if not b.behavioural] + [
            b for b in flat if b.behavioural
        ]
        self.n_spatial = sum(not b.behavioural for b in self.barriers)
        self.n_behavioural = len(self.barriers) - self.n_spatial
        self.behavioural = np.array([b.behavioural for b in self.barriers])
        self.low, self.high = check_box(action_low, action_high)
        self.m = self.low.size
        self.action_bound = np.maximum(np.abs(self.low), np.abs(self.high))
        g = float(gamma)
        if not np.isfinite(g) or g <= 0:
            raise ValueError(f"gamma must be positive, got {gamma}")
        self.gamma = g
        if dual not in ("elementwise", "l1"):
            raise ValueError(f"dual must be 'elementwise' or 'l1', got {dual!r}")
        self.dual = dual
        self.e_sdot_l1 = e_sdot_l1
        self.dt = float(dt)
        self.curvature = float(curvature)
        if not (math.isfinite(gain_max) and gain_max >= 1.0):
            raise ValueError(f"gain_max must be a finite number >= 1, got {gain_max!r}")
        self.gain_max = float(gain_max)
        if self.dt < 0 or self.curvature < 0:
            raise ValueError("dt and curvature must be >= 0")
        self.n_state = n_state
        self.e_sdot = self._bound("e_sdot", e_sdot)
        self.e_s = self._bound("e_s", e_s)
        self.needs_jacobian = self.dt > 0 or (self.e_s is not None and bool(np.any(self.e_s > 0)))
        self.tol = tol
        self.slack_weight = float(slack_weight)
        self.fallback = fallback
        self.solver = solver
        self.cascade = self.make_cascade()
        #: How the single-step hot path evaluates the barriers at one state (reused buffers).
        self.point_evaluator = PointEvaluator(self.barriers)
        self._row_builders: dict[int, SingleRowBuilder] = {}
        self._shapes: dict[int, tuple[tuple[int, ...], ...]] = {}
        self.motion: RowMotion | None = None  # rows of moving zones (set_zone_motion)
        max_idx = max(max(b.state_indices) for b in self.barriers)
        if n_state is not None and n_state <= max_idx:
            raise ValueError(f"n_state={n_state} but a barrier reads state index {max_idx}")

    def make_cascade(self, solver: str | None = None) -> QPCascade:
        """A new :class:`~ssp_gym.safety.qp.QPCascade` for this filter's rows and settings
        (each system of a batch keeps its own, warm-started)."""
        return QPCascade(
            self.m,
            self.n_spatial,
            self.n_behavioural,
            self.low,
            self.high,
            slack_weight=self.slack_weight,
            fallback=self.fallback,
            tol=self.tol,
            solver=self.solver if solver is None else solver,
        )

    def _bound(self, name: str, value) -> np.ndarray | None:
        if value is None:
            return None
        arr = np.asarray(value, dtype=float).reshape(-1)
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{name} must be finite and non-negative, got {arr}")
        if self.n_state is not None and arr.size != self.n_state:
            raise ValueError(f"{name} must have n_state={self.n_state} entries, got {arr.size}")
        return arr

    # ------------------------------------------------------------------------------------------
    def rows(
        self,
        s: np.ndarray,
        f: np.ndarray,
        g: np.ndarray,
        df: np.ndarray | None = None,
        dg: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw rows ``G (N, r, m)``, ``h (N, r)`` and barrier values ``(N, r)`` for a batch."""
        gm, h, b, _ = self.batch_rows(s, f, g, df, dg)
        return gm, h, b

    def batch_rows(
        self,
        s: np.ndarray,
        f: np.ndarray,
        g: np.ndarray,
        df: np.ndarray | None = None,
        dg: np.ndarray | None = None,
        *,
        e_sdot: np.ndarray | None = None,
        e_s: np.ndarray | None = None,
        gain_max: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`rows` and the barrier gradients ``(N, r, n)`` they were built from.
        ``e_sdot``, ``e_s`` ``(N, n)`` and ``gain_max`` ``(N,)``: per-system bounds in place of
        the filter's own (``None``: the filter's), for a batch whose systems adapt their
        bounds separately (:class:`~ssp_gym.safety.batch.BatchSafetyFilter`)."""
        n_sys, n = s.shape
        r = len(self.barriers)
        b = np.empty((n_sys, r))
        grad = np.empty((n_sys, r, n))
        hess = np.empty((n_sys, r, n, n)) if self.needs_jacobian else None
        for i, bar in enumerate(self.barriers):
            if hess is not None:
                b[:, i], grad[:, i], hess[:, i] = bar.evaluate(s)
            else:
                v, gl = bar.local_value_gradient(s[:, bar._idx])
                b[:, i] = v
                grad[:, i] = 0.0
                grad[:, i, bar._idx] = gl
        if gain_max is None:
            gain, bound = self.gain_max, self._control_bound()
        else:
            gain = np.asarray(gain_max, dtype=float).reshape(n_sys)
            bound = self.action_bound[None, :] * gain[:, None]
        gm, h = robust_cbf_rows(
            b,
            grad,
            hess,
            f,
            g,
            df,
            dg,
            gamma=self.gamma,
            e_sdot=self.e_sdot if e_sdot is None else e_sdot,
            e_s=self.e_s if e_s is None else e_s,
            action_bound=bound,
            dt=self.dt,
            curvature=self.curvature,
            dual=self.dual,
            e_sdot_l1=self.e_sdot_l1,
        )
        if self.motion is not None:  # zones that move: the rows' time derivative
            step_e_s = self.e_s if e_s is None else e_s
            h[:, self.motion.rows] += self.motion.rates_batch(s, grad, hess, step_e_s)
        if isinstance(gain, np.ndarray):
            if np.any(gain != 1.0):
                h = gain_robust_h(h, gain)
        elif gain != 1.0:
            h = gain_robust_h(h, gain)
        return gm, h, b, grad

    def check_inputs(self, s, a_des, f, g, df, dg, batch: bool):
        """The inputs as float arrays, their shapes and finiteness checked (``ValueError``
        naming the first bad one); ``batch``: every array has a leading ``N`` axis."""
        if not batch:
            return self._check_one(s, a_des, f, g, df, dg)
        s = np.asarray(s, dtype=float)
        a_des = np.asarray(a_des, dtype=float)
        f = np.asarray(f, dtype=float)
        g = np.asarray(g, dtype=float)
        nd = 2 if batch else 1
        if s.ndim != nd:
            raise ValueError(f"state must be {'(N, n)' if batch else '(n,)'}, got {s.shape}")
        n = s.shape[-1]
        if self.n_state is not None and n != self.n_state:
            raise ValueError(f"state has {n} entries, the filter expects n_state={self.n_state}")
        lead = s.shape[:-1]
        if a_des.shape != lead + (self.m,):
            raise ValueError(f"a_des must have shape {lead + (self.m,)}, got {a_des.shape}")
        if f.shape != lead + (n,) or g.shape != lead + (n, self.m):
            raise ValueError(
                f"f must be {lead + (n,)} and g {lead + (n, self.m)}, got {f.shape} and {g.shape}"
            )
        if self.needs_jacobian:
            if df is None or dg is None:
                raise ValueError("this filter needs df and dg (e_s > 0 or dt > 0)")
            df = np.asarray(df, dtype=float)
            dg = np.asarray(dg, dtype=float)
            if df.shape != lead + (n, n) or dg.shape != lead + (n, self.m, n):
                raise ValueError(
                    f"df must be {lead + (n, n)} and dg {lead + (n, self.m, n)}, "
                    f"got {df.shape} and {dg.shape}"
                )
        self._check_finite(s, a_des, f, g, df, dg)
        self._check_bound_sizes(n)
        return s, a_des, f, g, df, dg

    def _check_bound_sizes(self, n: int) -> None:
        if (self.e_s is not None and self.e_s.size != n) or (
            self.e_sdot is not None and self.e_sdot.size != n
        ):
            raise ValueError(f"e_s and e_sdot must have {n} entries (the state dimension)")

    def _check_one(self, s, a_des, f, g, df, dg):
        """:meth:`check_inputs` for one system (the hot path): the expected shapes are cached
        per state size, and the sizes of ``e_s`` / ``e_sdot`` are checked when the row builder
        for that size is made (:meth:`_row_builder`)."""
        s = np.asarray(s, dtype=float)
        a_des = np.asarray(a_des, dtype=float)
        f = np.asarray(f, dtype=float)
        g = np.asarray(g, dtype=float)
        if s.ndim != 1:
            raise ValueError(f"state must be (n,), got {s.shape}")
        n = s.shape[0]
        shapes = self._shapes.get(n)
        if shapes is None:
            if self.n_state is not None and n != self.n_state:
                raise ValueError(
                    f"state has {n} entries, the filter expects n_state={self.n_state}"
                )
            m = self.m
            shapes = self._shapes[n] = ((m,), (n,), (n, m), (n, n), (n, m, n))
        if a_des.shape != shapes[0]:
            raise ValueError(f"a_des must have shape {shapes[0]}, got {a_des.shape}")
        if f.shape != shapes[1] or g.shape != shapes[2]:
            raise ValueError(
                f"f must be {shapes[1]} and g {shapes[2]}, got {f.shape} and {g.shape}"
            )
        if self.needs_jacobian:
            if df is None or dg is None:
                raise ValueError("this filter needs df and dg (e_s > 0 or dt > 0)")
            df = np.asarray(df, dtype=float)
            dg = np.asarray(dg, dtype=float)
            if df.shape != shapes[3] or dg.shape != shapes[4]:
                raise ValueError(
                    f"df must be {shapes[3]} and dg {shapes[4]}, got {df.shape} and {dg.shape}"
                )
        # check s and a_des here; f, g, df, dg reach every row, whose finiteness is checked
        # once after they are built
        if not math.isfinite(sum(s.tolist()) + sum(a_des.tolist())):  # cheaper than numpy's
            self._check_finite(s, a_des, f, g, df, dg)
        return s, a_des, f, g, df, dg

    @staticmethod
    def _check_finite(s, a_des, f, g, df, dg) -> None:
        """Name the first input with NaN or inf (a one-reduction-per-array test)."""
        arrays = (("state", s), ("a_des", a_des), ("f", f), ("g", g), ("df", df), ("dg", dg))
        for name, arr in arrays:
            if arr is not None and not np.all(np.isfinite(np.asarray(arr, dtype=float))):
                raise ValueError(f"{name} contains NaN or inf")

    def filter_arrays(
        self,
        s: np.ndarray,
        a_des: np.ndarray,
        f: np.ndarray,
        g: np.ndarray,
        df: np.ndarray | None = None,
        dg: np.ndarray | None = None,
    ) -> FilterResult:
        """Filter one action given the dynamics as arrays ``f (n,)``, ``g (n, m)``,
        ``df (n, n)``, ``dg (n, m, n)`` at the observed state ``s (n,)``.

        This is the hot path: barriers are evaluated point-wise into preallocated buffers and
        the rows built by a cached :class:`~ssp_gym.safety.cbf.SingleRowBuilder` (the
        mathematics of :func:`~ssp_gym.safety.cbf.robust_cbf_rows_single`).
        """
        t0 = time.perf_counter()
        self._last_rows = None  # until this call's rows exist (refilter after a failed call)
        self._last_normalised = None  # their normalised form, once computed
        s, a_des, f, g, df, dg = self.check_inputs(s, a_des, f, g, df, dg, batch=False)
        n = s.shape[0]
        key = s.tobytes()
        points = self.point_evaluator
        if key != points.key:
            points.evaluate(s, key)
        b, grad, hess, hg = points.buffers(n)
        builder = self._row_builders.get(n)
        if builder is None:
            builder = self._row_builder(n)
        gm, h = builder(b, grad, hess, f, g, df, dg, hg)
        if self.motion is not None:  # zones that move: the rows' time derivative
            h[self.motion.rows] += self.motion.rates(s, grad, hess, self.e_s)
        if self.gain_max != 1.0:
            h = gain_robust_h(h, self.gain_max)
        # rows are normalised, G_i / ||G_i||; the violation of the clipped nominal is computed
        # on the raw rows and scaled (the same numbers, fewer operations)
        norm = np.sqrt(np.einsum("ij,ij->i", gm, gm))
        np.maximum(norm, 1e-9, out=norm)
        a0 = np.minimum(np.maximum(a_des, self.low), self.high)  # np.clip is slower here
        viol0 = gm @ a0
        viol0 -= h
        viol0 /= norm
        # f, g, df, dg reach every row: one finiteness test of the rows covers them (a NaN or
        # inf anywhere in G or h makes some entry of viol0 NaN or inf)
        viol = viol0.tolist()
        if not math.isfinite(sum(viol)):
            self._check_finite(s, a_des, f, g, df, dg)
            raise ValueError("the CBF rows are not finite (barrier values or derivatives overflow)")
        b = b.copy()
        self._last_rows = (gm, h, norm, b, n, key)
        if max(viol) <= 0.0:
            # the clipped nominal meets every row: it is the optimum (QPCascade.solve's first
            # case), and its residual is viol0
            slack = np.zeros(self.n_behavioural)
            return self._result(a0, a_des, "ok", None, "closed_form", 0, slack, b, viol0, t0)
        gn = gm / norm[:, None]
        hn = h / norm
        self._last_normalised = (gn, hn)
        a, status, fb, qps, it, slack = self.cascade.solve(gn, hn, a_des, a0, viol0)
        return self._result(a, a_des, status, fb, qps, it, slack, b, gn @ a - hn, t0)

    def refilter(self, a_des: np.ndarray) -> FilterResult:
        """Filter another nominal action at the state and dynamics of the last
        :meth:`filter_arrays` (or :meth:`filter`) call.

        The CBF rows do not depend on the nominal action, so they are reused and only the QP is
        solved again: the result is that of ``filter_arrays`` with the last call's state and
        dynamics and this ``a_des``. Raises ``RuntimeError`` when there was no such call or a
        setting (``e_sdot``, ``gamma``, ...) was assigned since.
        """
        t0 = time.perf_counter()
        last = self.__dict__.get("_last_rows")
        if last is None:
            raise RuntimeError(
                "refilter() needs a previous filter_arrays()/filter() call with the current "
                "settings"
            )
        a_des = np.asarray(a_des, dtype=float)
        if a_des.shape != (self.m,):
            raise ValueError(f"a_des must have shape {(self.m,)}, got {a_des.shape}")
        if not np.all(np.isfinite(a_des)):
            raise ValueError("a_des contains NaN or inf")
        gm, h, norm, b, _, _ = last
        normalised = self._last_normalised
        if normalised is None:
            gn = gm / norm[:, None]
            hn = h / norm
            self._last_normalised = normalised = (gn, hn)
        gn, hn = normalised
        a0 = np.minimum(np.maximum(a_des, self.low), self.high)
        viol0 = gn @ a0 - hn
        a, status, fb, qps, it, slack = self.cascade.solve(gn, hn, a_des, a0, viol0)
        return self._result(a, a_des, status, fb, qps, it, slack, b, gn @ a - hn, t0)

    def last_gradients(self) -> np.ndarray:
        """``grad b`` ``(r, n)`` of every row (in the order of :attr:`barriers`) at the state of
        the last :meth:`filter_arrays` (or :meth:`filter`) call, as its rows used them (a copy).

        Raises ``RuntimeError`` under the same conditions as :meth:`refilter`.
        """
        last = self.__dict__.get("_last_rows")
        if last is None:
            raise RuntimeError(
                "last_gradients() needs a previous filter_arrays()/filter() call with the current "
                "settings"
            )
        key = last[5]
        points = self.point_evaluator
        if key != points.key:  # the buffers hold a later barrier_values() state
            points.evaluate(np.frombuffer(key), key)
        return points.buffers(last[4])[1].copy()

    def barrier_values(self, s: np.ndarray) -> np.ndarray:
        """``b(s)`` of every row (in the order of :attr:`barriers`) at one state ``s (n,)``.

        Evaluated as :meth:`filter_arrays` evaluates them; a following :meth:`filter_arrays`
        call at the same state reuses this evaluation (a filter that checks the measured state
        after a step and then filters from it evaluates the barriers once).
        """
        s = np.asarray(s, dtype=float)
        if s.ndim != 1 or (self.n_state is not None and s.shape[0] != self.n_state):
            raise ValueError(f"state must be ({self.n_state},), got {s.shape}")
        if not math.isfinite(float(s.sum())):
            raise ValueError("state contains NaN or inf")
        key = s.tobytes()
        points = self.point_evaluator
        if key != points.key:
            points.evaluate(s, key)
        return points.buffers(s.shape[0])[0].copy()

    def min_spatial_value(self, s: np.ndarray) -> float:
        """The smallest spatial row's ``b(s)`` (``inf`` without spatial rows) at one state ``s``
        of the filter's state size: what a wrapper checks after every step. Shares
        :meth:`barrier_values`' evaluation (and its reuse by the next :meth:`filter_arrays`)."""
        key = s.tobytes()
        points = self.point_evaluator
        if key != points.key:
            if not math.isfinite(float(s.sum())):
                raise ValueError("state contains NaN or inf")
            points.evaluate(s, key)
        if not self.n_spatial:
            return math.inf
        return float(points.buffers(s.shape[0])[0][: self.n_spatial].min())

    def set_zone_motion(self, rows: Sequence[int] | None, velocity: np.ndarray | None = None,
                        velocity_error: np.ndarray | None = None,
                        centers: np.ndarray | None = None) -> None:
        """Rows ``rows`` ``(P,)`` move with zones now at ``centers`` ``(P, 3)`` (``None``: as
        they are), at ``velocity`` ``(P, 3)`` within ``velocity_error``, or are still again
        (``rows=None``): :func:`ssp_gym.safety.motion.update_row_motion`."""
        self.motion = update_row_motion(self, rows, velocity, velocity_error, centers)
        self._last_rows = None  # refilter()'s rows were built for the zones before

    def _row_builder(self, n: int) -> SingleRowBuilder:
        """The row builder for state size ``n`` with the current settings (cached)."""
        self._check_bound_sizes(n)
        builder = SingleRowBuilder(
            n,
            self.m,
            gamma=self.gamma,
            e_sdot=self.e_sdot,
            e_s=self.e_s,
            action_bound=self._control_bound(),
            dt=self.dt,
            curvature=self.curvature,
            dual=self.dual,
            e_sdot_l1=self.e_sdot_l1,
            need_box=self.needs_jacobian,
        )
        self._row_builders[n] = builder
        return builder

    def _control_bound(self) -> np.ndarray:
        """``a_bar`` as the rows' box terms use it: scaled by ``gain_max`` (the control term
        of a plant with gain ``k`` reaches ``k g a_bar``)."""
        if self.gain_max == 1.0:
            return self.action_bound
        return self.action_bound * self.gain_max

    def filter(self, s: np.ndarray, a_des: np.ndarray, model: ControlAffine) -> FilterResult:
        """Filter one action for a :class:`~ssp_gym.safety.protocols.ControlAffine` model."""
        if self.needs_jacobian:
            f, g, df, dg = model.fg_jacobian(np.asarray(s, dtype=float))
            return self.filter_arrays(s, a_des, f, g, df, dg)
        f, g = model.fg(np.asarray(s, dtype=float))
        return self.filter_arrays(s, a_des, f, g)

    def _result(self, a, a_des, status, fb, qps, it, slack, b, residual, t0) -> FilterResult:
        return FilterResult(
            action=a,
            nominal=a_des,
            status=status,
            fallback=fb,
            qp_status=qps,
            solve_time=time.perf_counter() - t0,
            iterations=it,
            barrier_values=b,
            slack=slack,
            behavioural=self.behavioural,
            residual=residual,
            action_low=self.low,
            action_high=self.high,
        )
