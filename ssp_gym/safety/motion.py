"""Time-varying CBF rows for zones that translate (tissue moving with breathing, a zone closing in).

A zone whose centre moves as ``c(t)`` makes its barrier a function of time, ``b(x, c(t))``. For
the built-in zones ``b(x, c) = B(x - c)`` (:class:`~ssp_gym.safety.Sphere`,
:class:`~ssp_gym.safety.Cylinder`: ``d b / d c = -grad b``) or ``B(phi(x) - c)`` (a point that
hangs off the state, as the PSM's shaft points: ``d b / d c = -J^-T grad b`` with ``J`` the
Jacobian of ``phi``; :meth:`~ssp_gym.safety.Barrier.center_gradient`). Along a trajectory

    ``d/dt b = grad b . sdot + (d b / d c) . v``,   ``v = dc/dt``,

so the CBF condition ``db/dt >= -gamma b`` gains the zone's term. With the velocity known up to
``|v_true - v| <= e_v`` per axis, its worst case is ``(d b / d c) . v - |d b / d c|^T e_v`` (the
dual-norm argument of :mod:`ssp_gym.safety.cbf`, point 1), which is added to the right-hand side
of the row ``G a <= h``:

    ``h += (d b / d c) . v - |d b / d c|^T e_v``.

``G`` does not change. With a state error ``e_s`` (the true state within ``[s - e_s, s +
e_s]``) the term is bounded over that box to first order, as the other terms of the row
(:mod:`ssp_gym.safety.cbf`, point 2): its gradient in the state is ``-H v`` for ``d b / d c =
-grad b`` (``H`` the barrier's Hessian), so ``(|H v| + |H| e_v)^T e_s`` is subtracted too (the
barrier's own Hessian stands in for the shaft points' ``H J``, which differs from it by the
shaft map's small curvature).

For a sphere ``b = ||x - c||^2 - r^2`` the term is ``-2 (x - c) . v``: a zone approaching the
state lowers ``h``, and the action must then move the state away at least as fast along the
normal; a zone moving away relaxes the row. With an uncertain velocity the
error term only ever tightens it.

**Sampled data.** The action is held for one control period ``dt``. In the safety layer's
``"convex"`` mode (:mod:`ssp_gym.wrappers.layer`, "Sampled data") the rows are imposed at the
sample and, for a barrier convex in ``y = x - c`` (the squared sphere distance),

    ``b(y_{k+1}) >= b(y_k) + grad B . (D_x - D_c)``,

``D_x = dt (f + g a + eps)`` the state's displacement over the held step and ``D_c = dt vbar``
the zone's, ``vbar`` its *average* velocity over the step. A row built with ``v = v(t_k)`` and
``e_v >= |vbar - v(t_k)|`` gives ``b(y_{k+1}) >= (1 - gamma dt) b(y_k) >= 0``: the relative
motion of zone and state is covered exactly as the state's own motion is. For a constant
velocity ``vbar = v`` (``e_v = 0``, exact). For a motion whose acceleration is bounded by
``a_max`` per axis, ``|vbar - v(t_k)| <= a_max dt / 2`` (the velocity's change grows at most
linearly over the step; its average over the step is half the end value); a periodic motion
``A sin(omega t + phi)`` has ``a_max = |A| omega^2`` (:func:`sampled_velocity_error`). A zone
that only jumps between samples (``set_nogo`` each step) is the same argument with ``vbar`` the
jump divided by ``dt``. The cylinder's smooth barrier and the shaft map are not exactly convex:
the layer's guard band covers the linearisation error, as for still zones.

**What is guaranteed, and what is not.** Under the filter's assumptions (model error within
``e_sdot``, state error within ``e_s``) and ``|vbar - v| <= e_v``, every sample keeps ``b >= 0``
whenever the QP is feasible, i.e. wherever the action box lets the state move away from the
zone at the zone's speed along the barrier's normal (plus the robust margins) without breaking
another hard row. A zone faster than the actuators, or one that corners the state against a
wall, makes the QP infeasible: the filter's fallback (:mod:`ssp_gym.safety.filter`) then takes
the action of largest margin and reports ``status == "fallback"``; it cannot prevent contact.

The moving rows are added to the continuous-time rows (``SafetyFilter(dt=0)``, which the
layer's ``"convex"`` and ``"none"`` modes use). The drift box (``dt > 0``) is refused with moving
rows: its box would also have to cover the zone's travel and the change of ``d b / d c`` over it,
which is not implemented.

A barrier whose zone is still has no moving row at all: its rows are computed exactly as
without this module (no added term, no added work).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ssp_gym.safety.barriers import Barrier
from ssp_gym.safety.per_system import PerSystemBarrier

__all__ = ["RowMotion", "sampled_velocity_error", "update_row_motion"]


def sampled_velocity_error(acceleration: np.ndarray, dt: float) -> np.ndarray:
    """``a_max dt / 2``: a bound on ``|vbar - v(t_k)|`` per axis, ``vbar`` the average velocity
    over ``[t_k, t_k + dt]`` of a motion whose acceleration is at most ``a_max`` per axis (module
    docstring, "Sampled data").

    >>> sampled_velocity_error(np.array([0.0, 0.0, 0.02]), 0.1).tolist()
    [0.0, 0.0, 0.001]
    """
    a = np.asarray(acceleration, dtype=np.float64)
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"acceleration bounds must be finite and >= 0, got {a.tolist()}")
    if not (np.isfinite(dt) and dt >= 0):
        raise ValueError(f"dt must be a finite number >= 0, got {dt!r}")
    return 0.5 * dt * a


class RowMotion:
    """The moving rows of a filter: row indices, their zones' velocities and velocity errors.

    Args:
        barriers: the filter's barriers (all of them, in row order).
        rows: ``(P,)`` indices of the rows whose zone moves; each must be a barrier that can be
            translated (:meth:`~ssp_gym.safety.Barrier.zone_center` not ``None``) on three
            consecutive state entries.
        velocity: ``(P, 3)`` the zones' velocities ``v`` (m/s, state units per second), or
            ``(N, P, 3)``: one per system of a batch (:attr:`per_system`), for rows that are
            :class:`~ssp_gym.safety.PerSystemBarrier` s (each system's member its own zone;
            members that cannot be translated must get zero velocity and error).
        velocity_error: the bounds ``e_v >= 0`` on ``|vbar - v|``, shaped as ``velocity``
            (default 0).

    :meth:`rates` gives the term ``(d b / d c) . v - |d b / d c|^T e_v`` of every moving row
    (module docstring) from the gradients the filter evaluated; :meth:`set` replaces the
    velocities in place (the per-step update of moving zones allocates nothing).
    """

    def __init__(self, barriers: Sequence[Barrier], rows: Sequence[int] | np.ndarray,
                 velocity: np.ndarray, velocity_error: np.ndarray | None = None) -> None:
        idx = np.asarray(rows, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            raise ValueError("RowMotion needs at least one moving row")
        if np.unique(idx).size != idx.size or idx.min() < 0 or idx.max() >= len(barriers):
            raise ValueError(
                f"moving rows must be distinct indices into the {len(barriers)} barriers, got "
                f"{idx.tolist()}")
        self.rows = idx
        v = np.asarray(velocity, dtype=np.float64)
        #: Whether the velocities are per system of a batch, ``(N, P, 3)``.
        self.per_system = v.ndim == 3
        starts: list[int] = []
        #: rows whose ``d b / d c`` is not ``-grad b`` (asked of the barrier): (position,
        #: barrier, state slice); per-system rows (asked of each member)
        self._custom: list[tuple[int, Barrier, slice]] = []
        self._systems: list[tuple[int, PerSystemBarrier, slice]] = []
        for p, r in enumerate(idx.tolist()):
            bar = barriers[r]
            if isinstance(bar, PerSystemBarrier) and not self.per_system:
                raise ValueError(f"row {r} holds one barrier per system: give per-system "
                                 "velocities (N, P, 3)")
            if not isinstance(bar, PerSystemBarrier) and bar.zone_center() is None:
                raise ValueError(f"row {r} ({bar!r}) cannot be translated: its barrier has no "
                                 "zone centre (Barrier.zone_center)")
            si = bar.state_indices
            if len(si) != 3 or any(b - a != 1 for a, b in zip(si, si[1:])):
                raise ValueError(f"row {r} ({bar!r}) must read 3 consecutive state entries to "
                                 f"move with a 3-D zone, got state_indices {si}")
            starts.append(si[0])
            if isinstance(bar, PerSystemBarrier):
                self._systems.append((p, bar, slice(si[0], si[0] + 3)))
            elif not type(bar).__dict__.get("center_gradient_is_minus_gradient", False):
                self._custom.append((p, bar, slice(si[0], si[0] + 3)))
        self._start = np.asarray(starts)
        #: one state slice shared by every moving row (the common case), else ``None``
        self._common = slice(starts[0], starts[0] + 3) if len(set(starts)) == 1 else None
        self._cols = self._start[:, None] + np.arange(3)[None, :]
        shape = (v.shape[0], idx.size, 3) if self.per_system else (idx.size, 3)
        self.velocity = np.zeros(shape)
        self.velocity_error = np.zeros(shape)
        self.set(v, velocity_error)

    def set(self, velocity: np.ndarray, velocity_error: np.ndarray | None = None) -> None:
        """New velocities and errors (``None``: zero), shaped as at construction, checked and
        copied into the arrays the rows read."""
        v = np.asarray(velocity, dtype=np.float64)
        shape = self.velocity.shape
        # (a finite sum: every entry finite; cheaper than isfinite on every step)
        if v.shape != shape or not math.isfinite(float(v.sum())):
            raise ValueError(f"velocity must be finite with shape {shape}, got {v.shape}")
        if velocity_error is None:
            self.velocity_error[...] = 0.0
        else:
            e = np.asarray(velocity_error, dtype=np.float64)
            if e.shape != shape or not math.isfinite(float(e.sum())) or (e.size and e.min() < 0):
                raise ValueError(
                    f"velocity_error must be finite, >= 0, with shape {shape}, got {e.shape}")
            self.velocity_error[...] = e
        self.velocity[...] = v

    def center_gradients(self, s: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``d b / d c`` ``(P, 3)`` of the moving rows at the state ``s`` ``(n,)``, from the
        gradients ``grad`` ``(r, n)`` of all rows there."""
        sub = grad[self.rows]
        dc = -(sub[:, self._common] if self._common is not None
               else np.take_along_axis(sub, self._cols, axis=1))
        for p, bar, sl in self._custom:
            dc[p] = bar.center_gradient(s[sl], grad[self.rows[p], sl])
        return dc

    def _slice_cols(self, m: np.ndarray) -> np.ndarray:
        """The moving rows' columns of their own state slice: ``m (..., P, n, n)`` to
        ``(..., P, n, 3)``."""
        if self._common is not None:
            return m[..., self._common]
        idx = np.broadcast_to(self._cols[:, None, :], m.shape[:-1] + (3,))
        return np.take_along_axis(m, idx, axis=-1)

    def _box_term(self, hess: np.ndarray, e_s: np.ndarray, v: np.ndarray,
                  e: np.ndarray) -> np.ndarray:
        """``(|H v| + |H| e_v)^T e_s`` per moving row (module docstring): ``hess (..., P, n,
        n)`` the rows' Hessians, ``v``, ``e`` ``(..., P, 3)``."""
        hs = self._slice_cols(hess)
        sens = np.abs(np.einsum("...jk,...k->...j", hs, v))
        sens += np.einsum("...jk,...k->...j", np.abs(hs), e)
        if e_s.ndim == 2:  # one state error per system of a batch: e_s (N, n), sens (N, P, n)
            return np.einsum("npj,nj->np", sens, e_s)
        return sens @ e_s

    def rates(self, s: np.ndarray, grad: np.ndarray, hess: np.ndarray | None = None,
              e_s: np.ndarray | None = None) -> np.ndarray:
        """``(P,)`` the term ``(d b / d c) . v - |d b / d c|^T e_v`` of every moving row at the
        state ``s`` ``(n,)``, gradients ``grad`` ``(r, n)``; with the Hessians ``hess`` ``(r, n,
        n)`` and a state error ``e_s`` ``(n,)``, less its change over the state box (module
        docstring)."""
        if self.per_system:
            raise ValueError("per-system velocities: use rates_batch on the whole batch")
        dc = self.center_gradients(s, grad)
        out = np.einsum("pi,pi->p", dc, self.velocity) - np.einsum(
            "pi,pi->p", np.abs(dc), self.velocity_error)
        if hess is not None and e_s is not None:
            out -= self._box_term(hess[self.rows], e_s, self.velocity, self.velocity_error)
        return out

    def rates_batch(self, s: np.ndarray, grad: np.ndarray, hess: np.ndarray | None = None,
                    e_s: np.ndarray | None = None) -> np.ndarray:
        """:meth:`rates` for a batch of states ``s`` ``(N, n)``, gradients ``(N, r, n)``,
        Hessians ``(N, r, n, n)``: ``(N, P)`` (per system's velocities when
        :attr:`per_system`, else the same ones); ``e_s`` ``(n,)``, or ``(N, n)`` one per
        system."""
        if not self.per_system:
            per = e_s is not None and np.ndim(e_s) == 2
            return np.stack([self.rates(s[i], grad[i], None if hess is None else hess[i],
                                        e_s[i] if per else e_s)
                             for i in range(s.shape[0])])
        if s.shape[0] != self.velocity.shape[0]:
            raise ValueError(f"per-system velocities of {self.velocity.shape[0]} systems, got "
                             f"a batch of {s.shape[0]}")
        sub = grad[:, self.rows]  # (N, P, n)
        dc = -(sub[:, :, self._common] if self._common is not None
               else np.take_along_axis(sub, self._cols[None], axis=2))
        for p, bar, sl in self._custom:
            for i in range(s.shape[0]):
                dc[i, p] = bar.center_gradient(s[i, sl], grad[i, self.rows[p], sl])
        for p, bar, sl in self._systems:
            dc[:, p] = bar.center_gradients(s[:, sl], grad[:, self.rows[p], sl])
        out = np.einsum("npi,npi->np", dc, self.velocity) - np.einsum(
            "npi,npi->np", np.abs(dc), self.velocity_error)
        if hess is not None and e_s is not None:
            out -= self._box_term(hess[:, self.rows], e_s, self.velocity, self.velocity_error)
        return out


def update_row_motion(filt: Any, rows: Sequence[int] | None, velocity: np.ndarray | None,
                      velocity_error: np.ndarray | None,
                      centers: np.ndarray | None) -> RowMotion | None:
    """The :class:`RowMotion` of :meth:`ssp_gym.safety.SafetyFilter.set_zone_motion` (its
    ``motion`` after the call): the filter's current one updated in place when the rows are the
    same, a new one otherwise, ``None`` for ``rows=None``. ``centers`` ``(P, 3)`` moves the rows'
    barriers (and the filter's planned copies of them,
    :meth:`~ssp_gym.safety.point_eval.PointEvaluator.move_centers`). Raises ``ValueError`` for
    a filter with the drift box (``dt > 0``, module docstring) and on malformed arrays."""
    if rows is None:
        return None
    motion = filt.motion
    if motion is None or not (rows is motion.rows or np.array_equal(motion.rows, rows)):
        if filt.dt > 0:
            raise ValueError(
                "moving zones need the continuous-time rows (dt = 0: the safety layer's "
                "sampled_data='convex' or 'none'); the drift box does not cover a zone's travel "
                "(ssp_gym.safety.motion)")
        if velocity is None:
            raise ValueError("give the moving rows' velocity (P, 3)")
        motion = RowMotion(filt.barriers, rows, velocity, velocity_error)
    elif velocity is not None:
        motion.set(velocity, velocity_error)
    if centers is not None:
        if motion.per_system:
            raise ValueError("per-system rows are moved with PerSystemBarrier.move_members")
        c = np.asarray(centers, dtype=np.float64)
        if c.shape != motion.velocity.shape or not math.isfinite(float(c.sum())):
            raise ValueError(f"centers must be finite with shape {motion.velocity.shape}, got "
                             f"{c.shape}")
        filt.point_evaluator.move_centers(motion.rows.tolist(), c)
    return motion
