"""Barriers that keep two instruments apart: one row per capsule pair of their chains.

Two PSM-like instruments (:class:`~ssp_gym.safety.capsules.RCMInstrument`) with tips
``x_a = s[ia]`` and ``x_b = s[ib]`` of one state (a filter over both arms: the state is both
tips) clash when a capsule of one touches a capsule of the other. The margin of capsule pair
``(i, j)`` (segment ``i`` of ``a``, ``j`` of ``b``),

    ``h_ij(s) = dist(seg_i^a(x_a), seg_j^b(x_b)) - r_i^a - r_j^b - clearance``

(:func:`~ssp_gym.safety.capsules.instrument_margins`), is a barrier on the six entries
``ia + ib``: its gradient couples the two arms' actions in one QP row, so the filter may move
either arm (or both) to keep them apart, whichever changes the nominal action least.

**One evaluation per state for all pairs.** The filter asks each barrier for its value,
gradient and Hessian at the same state. :class:`InstrumentPair` evaluates all pairs at once
and keeps the last state's result, so the pairs' barriers (:class:`InstrumentBarrier`, one per
row) share one evaluation. The Hessian (the robust rows' sensitivity over the state box,
:mod:`ssp_gym.safety.cbf`) is the central difference of the analytic gradients, all
``2 * 6`` displaced states in the same batched call. Where the closest features of two
segments switch, the gradient has a kink and the difference reads a large curvature: the
robust row is then more cautious, never less.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ssp_gym import kernels
from ssp_gym.safety.barriers import Barrier
from ssp_gym.safety.capsules import LENGTH_TOL, RCMInstrument, instrument_margins

__all__ = ["InstrumentPair", "InstrumentBarrier", "PSMInstrument", "instrument_barriers"]

#: Relative step of the Hessian's central differences (as :meth:`Barrier.local_hessian`).
_FD_STEP = 1e-6
_EZ = np.array([0.0, 0.0, 1.0])


class PSMInstrument:
    """A PSM's capsule chain ``[rcm, wrist-pitch point, wrist-yaw point, tip]`` from its tip
    position and a known yaw interval: exact where :class:`~ssp_gym.safety.capsules.
    RCMInstrument` bounds the wrist-pitch point over every yaw.

    With the tool pointing down (roll and pitch held), the wrist-yaw point is ``o = tip +
    tip_offset e_z`` and the wrist-pitch point is ``o + wrist_link n``, ``n = P w / |P w|``:
    ``w = rcm - o`` projected (``P = I - z z^T``) onto the plane normal to the yaw axis
    ``z = Rz(yaw) yaw_axis`` (horizontal), the shaft passing through the remote centre of
    motion (the PSM's inverse kinematics, :func:`ssp_gym.envs.kinematics.inverse_kinematics`).
    Its Jacobian in the tip is ``I - wrist_link (I - n n^T) P / |P w|``.

    Over one control step the yaw moves within an interval the filter knows (from the measured
    yaw towards its target, which the filter does not change: :meth:`set_yaw`); the chain is
    taken at the interval's middle, and the shaft and wrist capsules are grown by how far the
    pitch point can turn within half of it: ``|d pitch / d yaw| <= sqrt(2) wrist_link
    tan(alpha)`` (``alpha``: the shaft's largest tilt from vertical, ``tan_tilt``), since only
    the horizontal part of ``w`` turns with ``z`` and ``|P w| >= |w_z|``.

    Args:
        rcm: ``(3,)`` remote centre of motion, metres.
        tip_offset: wrist-yaw point height above the tip, metres.
        wrist_link: wrist-pitch to wrist-yaw point distance, metres.
        yaw_axis: ``(3,)`` horizontal unit yaw axis at yaw 0.
        radii: ``(3,)`` the instrument's radius over shaft, wrist and jaws, metres.
        tan_tilt: bound on ``tan`` of the shaft's tilt over the workspace.
    """

    def __init__(self, rcm: Any, tip_offset: float, wrist_link: float, yaw_axis: Any,
                 radii: Any, tan_tilt: float) -> None:
        self.rcm = np.asarray(rcm, dtype=np.float64).reshape(3)
        self.tip_offset, self.wrist_link = float(tip_offset), float(wrist_link)
        axis = np.asarray(yaw_axis, dtype=np.float64).reshape(3)
        if abs(axis[2]) > 1e-9 or abs(np.linalg.norm(axis) - 1.0) > 1e-9:
            raise ValueError(f"yaw_axis must be a horizontal unit vector, got {axis.tolist()}")
        self.axis0 = axis
        self.radii = np.asarray(radii, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(self.radii)) and np.all(self.radii >= 0)):
            raise ValueError(f"radii must be 3 finite non-negative numbers, got {radii!r}")
        self.turn_rate = math.sqrt(2.0) * self.wrist_link * float(tan_tilt)
        self.set_yaw(0.0, 0.0)

    def set_yaw(self, yaw: float, half_width: float) -> None:
        """The yaw interval of the next step: ``[yaw - half_width, yaw + half_width]``."""
        c, s = math.cos(yaw), math.sin(yaw)
        a = self.axis0
        self.z = np.array([c * a[0] - s * a[1], s * a[0] + c * a[1], 0.0])
        self.rho = self.turn_rate * abs(float(half_width))
        self.capsule_radii = self.radii + np.array([self.rho, self.rho, 0.0])

    def _pitch(self, tip: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        o = tip + self.tip_offset * _EZ
        w = self.rcm - o
        pw = w - (w @ self.z)[..., None] * self.z
        norm = np.linalg.norm(pw, axis=-1, keepdims=True)
        if np.any(norm <= LENGTH_TOL):
            raise ValueError("the wrist-yaw point is on the yaw axis through the RCM: the "
                             "wrist direction is undefined")
        return o, pw / norm, norm

    def chain(self, tip: Any) -> np.ndarray:
        """``(..., 4, 3)`` the chain ``[rcm, wrist-pitch point, wrist-yaw point, tip]``."""
        tip = np.asarray(tip, dtype=np.float64)
        o, n, _ = self._pitch(tip)
        rcm = np.broadcast_to(self.rcm, tip.shape)
        return np.stack((rcm, o + self.wrist_link * n, o, tip), axis=-2)

    def chain_jacobian(self, tip: Any) -> np.ndarray:
        """``(..., 4, 3, 3)`` ``dP_k / dtip``: zero for the RCM, the class docstring's for the
        wrist-pitch point, the identity for the wrist-yaw point and the tip."""
        tip = np.asarray(tip, dtype=np.float64)
        _, n, norm = self._pitch(tip)
        eye = np.broadcast_to(np.eye(3), (*tip.shape[:-1], 3, 3))
        proj = np.eye(3) - np.outer(self.z, self.z)
        dn = (eye - n[..., :, None] * n[..., None, :]) @ proj / norm[..., None]
        return np.stack((np.zeros_like(eye), eye - self.wrist_link * dn, eye, eye), axis=-3)


class InstrumentPair:
    """Two instruments whose tips are entries of one state, evaluated for all capsule pairs.

    Args:
        a, b: the instruments.
        clearance: metres the capsules must keep apart (subtracted from every margin).
        tips: the six state entries ``(x_a, y_a, z_a, x_b, y_b, z_b)``.
    """

    def __init__(self, a: RCMInstrument | PSMInstrument, b: RCMInstrument | PSMInstrument,
                 clearance: float,
                 tips: Sequence[int] = (0, 1, 2, 3, 4, 5)) -> None:
        clearance = float(clearance)
        if not (np.isfinite(clearance) and clearance >= 0):
            raise ValueError(f"clearance must be a finite non-negative number (metres), got "
                             f"{clearance!r}")
        if len(tuple(tips)) != 6:
            raise ValueError(f"tips must name 6 state entries (both tips), got {tips!r}")
        self.a, self.b = a, b
        self.clearance = clearance
        self.tips = tuple(int(i) for i in tips)
        self._key: bytes | None = None
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        #: Whether :meth:`at` runs the compiled kernel (:func:`ssp_gym.kernels.instrument_all`:
        #: two PSM instruments and numba), and its parameter arrays.
        self.compiled = (kernels.JIT_ENABLED and isinstance(a, PSMInstrument)
                         and isinstance(b, PSMInstrument))
        self._params: tuple[np.ndarray, ...] | None = None

    def forget(self) -> None:
        """Drop the kept evaluation (the instruments' yaw intervals changed)."""
        self._key = None
        self._params = None

    def _kernel_params(self) -> tuple[np.ndarray, ...]:
        if self._params is None:
            a, b = self.a, self.b
            self._params = (np.stack([a.rcm, b.rcm]), np.stack([a.z, b.z]),
                            np.array([a.tip_offset, b.tip_offset]),
                            np.array([a.wrist_link, b.wrist_link]),
                            np.stack([a.capsule_radii, b.capsule_radii]))
        return self._params

    def values_gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Margins ``(N, 3, 3)`` and gradients ``(N, 3, 3, 6)`` at tips ``x`` ``(N, 6)``."""
        res = instrument_margins(self.a, x[:, :3], self.b, x[:, 3:], self.clearance)
        return res.values, np.concatenate((res.grad_a, res.grad_b), axis=-1)

    def hessians(self, x: np.ndarray) -> np.ndarray:
        """Hessians ``(N, 3, 3, 6, 6)`` by central differences of the gradients."""
        n = x.shape[0]
        step = _FD_STEP * np.maximum(1.0, np.abs(x))  # (N, 6)
        disp = np.zeros((n, 12, 6))
        idx = np.arange(6)
        disp[:, idx, idx] = step
        disp[:, 6 + idx, idx] = -step
        _, grads = self.values_gradients((x[:, None, :] + disp).reshape(-1, 6))
        grads = grads.reshape(n, 12, 3, 3, 6)
        hess = (grads[:, :6] - grads[:, 6:]) / (2.0 * step[:, :, None, None, None])
        hess = np.moveaxis(hess, 1, -1)  # (N, 3, 3, 6 gradient entry, 6 displaced entry)
        return 0.5 * (hess + np.swapaxes(hess, -1, -2))

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Margins ``(3, 3)``, gradients ``(3, 3, 6)`` and Hessians ``(3, 3, 6, 6)`` at one
        point ``x`` ``(6,)``, computed once per point (the last point's result is kept)."""
        key = x.tobytes()
        if key != self._key or self._last is None:
            if self.compiled:
                v, g, h = np.empty((3, 3)), np.empty((3, 3, 6)), np.empty((3, 3, 6, 6))
                kernels.instrument_all(x, *self._kernel_params(), self.clearance, v, g, h)
                self._last = (v, g, h)
            else:
                v, g = self.values_gradients(x[None])
                self._last = (v[0], g[0], self.hessians(x[None])[0])
            self._key = key
        return self._last


class InstrumentBarrier(Barrier):
    """Capsule pair ``(i, j)`` of an :class:`InstrumentPair`: safe where the pair's margin is
    non-negative (module docstring). A spatial barrier: the filter never relaxes it."""

    #: It couples two arms' entries (the deadlock escape does not steer around it).
    couples_arms = True

    def __init__(self, pair: InstrumentPair, i: int, j: int) -> None:
        super().__init__(pair.tips)
        if not (0 <= int(i) < 3 and 0 <= int(j) < 3):
            raise ValueError(f"capsule pair ({i}, {j}) out of range: each chain has 3 segments")
        self.pair, self.i, self.j = pair, int(i), int(j)

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, g = self.pair.values_gradients(x)
        return v[:, self.i, self.j], g[:, self.i, self.j]

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self.pair.hessians(x)[:, self.i, self.j]

    def shared_evaluation(self) -> tuple[InstrumentPair, tuple[int, int]]:
        """The joint evaluation this barrier is an entry of: ``pair.at(x)`` at ``[i, j]`` (the
        filter's point evaluator calls it once for every capsule pair of the two instruments,
        :mod:`ssp_gym.safety.point_eval`)."""
        return self.pair, (self.i, self.j)

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        # (views of the pair's kept evaluation: the filter copies them into its buffers, and
        # the pair makes new arrays for every new point)
        v, g, h = self.pair.at(np.ascontiguousarray(x, dtype=np.float64))
        return float(v[self.i, self.j]), g[self.i, self.j], h[self.i, self.j]

    def __repr__(self) -> str:
        return f"InstrumentBarrier(pair=({self.i}, {self.j}), clearance={self.pair.clearance})"


def instrument_barriers(pair: InstrumentPair, exempt: np.ndarray | None = None
                        ) -> list[InstrumentBarrier]:
    """One :class:`InstrumentBarrier` per capsule pair of ``pair`` not marked in ``exempt``
    (``(3, 3)`` bool; e.g. the env's ``instrument_exempt()`` during a handover)."""
    mask = np.zeros((3, 3), bool) if exempt is None else np.asarray(exempt, dtype=bool)
    if mask.shape != (3, 3):
        raise ValueError(f"exempt must be a (3, 3) bool mask, got shape {mask.shape}")
    return [InstrumentBarrier(pair, i, j) for i in range(3) for j in range(3) if not mask[i, j]]
