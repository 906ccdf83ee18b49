"""Barriers for tool points that the shaft's tilt and the yaw move relative to the tip.

The filter's state is the tip position ``p``; the env counts a collision when any checked tool
point enters a zone. Points at fixed offsets from the tip (the wrist-yaw point, the tip, the
midpoint between them) get shifted copies of the zone (:func:`~ssp_gym.wrappers.zones.
zone_barriers`). The points above the wrist (the wrist-pitch point and the midpoint towards it)
turn with the shaft, which passes through the remote centre of motion, and with the yaw. The env
describes them (:meth:`ssp_gym.envs.psm_env.PSMEnv.tool_point_geometry`): point ``k`` lies within
``r_k`` of

    ``phi_k(p) = p + base_k + lever_k (e_z + v / |v|) / 2``,  ``v = pivot - p``,

for every pose in the workspace. :class:`ShaftPointBarrier` is ``b_k(p) = B(phi_k(p))`` with
``B`` the zone's barrier grown by ``r_k`` (and the guard band): ``b_k >= 0`` puts the ball, so
the point, outside the zone. Its gradient and Hessian carry the Jacobian of ``phi_k`` (exact).

The sampled-data argument of the layer (``sampled_data="convex"``) needs ``b(p + D) >= b(p) +
grad b . D`` over one step; ``phi_k`` is not affine, but its second derivative is at most
``lever_k / |v|^2`` (below 0.8 /m here), so over a 5 mm step ``phi_k`` leaves its linearisation
by less than 0.01 mm -- far inside the 1 mm guard band.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ssp_gym import kernels
from ssp_gym.envs.zones import CylinderZone, SphereZone, Zone
from ssp_gym.safety import Barrier, Cylinder, Sphere
from ssp_gym.wrappers.zones import zone_barriers

__all__ = ["ShaftPointBarrier", "tool_point_barriers"]

_EZ = np.array([0.0, 0.0, 1.0])
_I3 = np.eye(3)


class ShaftPointBarrier(Barrier):
    """``b(p) = inner(p + base + lever (e_z + v/|v|) / 2)``, ``v = pivot - p`` (module docstring).

    Args:
        inner: a barrier on 3-D world positions (its own ``state_indices`` are not used: it is
            evaluated on the mapped point directly).
        base: constant offset ``(3,)`` of the point from the tip, metres.
        lever: length along the shaft direction's bisector, metres (``>= 0``).
        pivot: ``(3,)``, the point the shaft direction ``v`` aims at.
        state_indices: where the tip position sits in the filter's state.
    """

    def __init__(self, inner: Barrier, base: Sequence[float], lever: float,
                 pivot: Sequence[float], state_indices: Sequence[int] = (0, 1, 2)) -> None:
        super().__init__(state_indices)
        if len(self.state_indices) != 3 or len(inner.state_indices) != 3:
            raise ValueError("a shaft point barrier maps 3-D tip positions to 3-D points")
        if not (np.isfinite(lever) and lever >= 0):
            raise ValueError(f"lever must be a non-negative length, got {lever}")
        self.inner = inner
        self.base = np.asarray(base, dtype=np.float64).reshape(3)
        self.lever = float(lever)
        self.pivot = np.asarray(pivot, dtype=np.float64).reshape(3)
        self._k = 0.5 * self.lever
        # the built-in zones' float path (only for the exact classes: a subclass may differ)
        self._inner_floats = (
            inner.point_floats3 if type(inner) in (Sphere, Cylinder) and len(
                inner.state_indices) == 3 else None
        )
        self._pivot_t = tuple(self.pivot.tolist())
        self._base_t = tuple(self.base.tolist())
        axis = getattr(inner, "axis", None)
        if axis is not None:  # the deadlock escape turns around a cylinder's axis
            self.axis = axis

    def _map(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = self.pivot - x
        nv = np.sqrt(np.einsum("ij,ij->i", v, v))
        if np.any(nv < 1e-9):
            raise ValueError("tip position at the shaft's pivot: the tool geometry is undefined")
        vh = v / nv[:, None]
        return x + self.base + self._k * (_EZ + vh), vh, nv

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi, vh, nv = self._map(x)
        val, g = self.inner.local_value_gradient(phi)
        gv = np.einsum("ij,ij->i", g, vh)
        # J = I - k (I - vh vh^T) / |v| is symmetric, so J^T g = g - k (g - (g.vh) vh) / |v|
        return val, g - (self._k / nv)[:, None] * (g - gv[:, None] * vh)

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        phi, vh, nv = self._map(x)
        val, g, h = self.inner.local_all(phi)
        gv = np.einsum("ij,ij->i", g, vh)
        outer = vh[:, :, None] * vh[:, None, :]
        jac = _I3 - (self._k / nv)[:, None, None] * (_I3 - outer)
        grad = np.einsum("nij,nj->ni", jac, g)
        # sum_i g_i d2 phi_i / dp_j dp_k, with d2 vh_i / dv_j dv_k
        #   = (3 vh_i vh_j vh_k - d_ij vh_k - d_ik vh_j - d_jk vh_i) / |v|^2 (dv/dp = -I twice)
        second = (3.0 * gv[:, None, None] * outer - g[:, :, None] * vh[:, None, :]
                  - vh[:, :, None] * g[:, None, :] - gv[:, None, None] * _I3)
        hess = jac @ h @ jac + (self._k / nv**2)[:, None, None] * second
        return val, grad, hess

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self.local_all(x)[2]

    point_floats3_exact = True  # point_all is point_floats3 made into arrays

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        val, g, h = self.point_floats3(*x.tolist())
        return val, np.array(g), np.array(h)

    def jit_point_params(self) -> tuple[int, np.ndarray] | None:
        """The compiled kernel's kind and row (:mod:`ssp_gym.kernels`): the inner zone's
        with the shaft map, when the inner barrier is a plain sphere or cylinder."""
        if type(self) is not ShaftPointBarrier or self._inner_floats is None:
            return None
        inner = self.inner.jit_point_params()
        if inner is None:
            return None
        return kernels.shaft_params(inner, self.pivot, self.base, self._k)

    def zone_center(self) -> np.ndarray | None:
        """The inner zone's centre when it can be translated (a moving zone,
        :mod:`ssp_gym.safety.motion`), else ``None``."""
        return self.inner.zone_center()

    def set_zone_center(self, center: np.ndarray) -> None:
        """Translate the inner zone to ``center``."""
        self.inner.set_zone_center(center)

    def center_gradient(self, x: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``d b / d c = -J^-1 grad`` at the tip ``x`` with ``grad = J^T g`` the barrier's
        gradient (``g`` the inner zone's, whose ``d / d c`` is ``-g``): ``J = (1 - c) I + c u
        u^T`` (``u = v / |v|``, ``c = k / |v|``) is symmetric with ``J^-1 = (I - c u u^T) / (1 -
        c)``."""
        if not self.inner.center_gradient_is_minus_gradient:
            raise TypeError(f"{self.inner!r} is not a translated zone barrier")
        x0, x1, x2 = x.tolist()
        p0, p1, p2 = self._pivot_t
        v0, v1, v2 = p0 - x0, p1 - x1, p2 - x2
        nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        u0, u1, u2 = v0 / nv, v1 / nv, v2 / nv
        c = self._k / nv
        g0, g1, g2 = grad.tolist()
        cu = c * (u0 * g0 + u1 * g1 + u2 * g2)
        scale = -1.0 / (1.0 - c)
        return np.array(((g0 - cu * u0) * scale, (g1 - cu * u1) * scale, (g2 - cu * u2) * scale))

    def point_floats3(self, x0: float, x1: float, x2: float) -> tuple[float, tuple, tuple]:
        """Value, gradient and Hessian (nested tuples) at the tip position ``(x0, x1, x2)``."""
        # the single-step filter's hot path: the formulas of local_all on one point, in Python
        # floats (numpy calls dominate at this size). With u = v / |v|, c = k / |v| and the
        # inner barrier's g, H at phi: J = (1 - c) I + c u u^T, so with w = H u, s = u.H u,
        # J H J = (1 - c)^2 H + c (1 - c) (u w^T + w u^T) + c^2 s u u^T.
        p0, p1, p2 = self._pivot_t
        v0, v1, v2 = p0 - x0, p1 - x1, p2 - x2
        nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if nv < 1e-9:
            raise ValueError("tip position at the shaft's pivot: the tool geometry is undefined")
        u0, u1, u2 = v0 / nv, v1 / nv, v2 / nv
        k = self._k
        b0, b1, b2 = self._base_t
        phi0, phi1, phi2 = x0 + b0 + k * u0, x1 + b1 + k * u1, x2 + b2 + k * (1.0 + u2)
        if self._inner_floats is not None:  # Sphere / Cylinder: no arrays in between
            val, (g0, g1, g2), h = self._inner_floats(phi0, phi1, phi2)
        else:
            val, g, h = self.inner.point_all(np.array((phi0, phi1, phi2)))
            g0, g1, g2 = g.tolist()
            h = h.tolist()
        (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = h
        gv = g0 * u0 + g1 * u1 + g2 * u2
        c = k / nv
        grad = (g0 - c * (g0 - gv * u0), g1 - c * (g1 - gv * u1), g2 - c * (g2 - gv * u2))
        w0 = h00 * u0 + h01 * u1 + h02 * u2
        w1 = h10 * u0 + h11 * u1 + h12 * u2
        w2 = h20 * u0 + h21 * u1 + h22 * u2
        s = u0 * w0 + u1 * w1 + u2 * w2
        a, bb, cs = (1.0 - c) * (1.0 - c), c * (1.0 - c), c * c * s
        # (c / |v|) (3 gv u u^T - g u^T - u g^T - gv I): the second derivative of phi; with
        # t = (c^2 s + 3 gv c / |v|) the u u^T coefficient, entry (i, j) of the Hessian is
        # a h_ij + bb (u_i w_j + w_i u_j) + t u_i u_j - q (g_i u_j + u_i g_j) - q gv delta_ij
        q = c / nv
        t = cs + 3.0 * q * gv
        qg = q * gv
        e00 = a * h00 + 2.0 * (bb * u0 * w0 - q * g0 * u0) + t * u0 * u0 - qg
        e11 = a * h11 + 2.0 * (bb * u1 * w1 - q * g1 * u1) + t * u1 * u1 - qg
        e22 = a * h22 + 2.0 * (bb * u2 * w2 - q * g2 * u2) + t * u2 * u2 - qg
        e01 = a * h01 + bb * (u0 * w1 + w0 * u1) + t * u0 * u1 - q * (g0 * u1 + u0 * g1)
        e10 = a * h10 + bb * (u1 * w0 + w1 * u0) + t * u1 * u0 - q * (g1 * u0 + u1 * g0)
        e02 = a * h02 + bb * (u0 * w2 + w0 * u2) + t * u0 * u2 - q * (g0 * u2 + u0 * g2)
        e20 = a * h20 + bb * (u2 * w0 + w2 * u0) + t * u2 * u0 - q * (g2 * u0 + u2 * g0)
        e12 = a * h12 + bb * (u1 * w2 + w1 * u2) + t * u1 * u2 - q * (g1 * u2 + u1 * g2)
        e21 = a * h21 + bb * (u2 * w1 + w2 * u1) + t * u2 * u1 - q * (g2 * u1 + u2 * g1)
        hess = ((e00, e01, e02), (e10, e11, e12), (e20, e21, e22))
        return float(val), grad, hess

    def __repr__(self) -> str:
        return (f"ShaftPointBarrier({self.inner!r}, base={self.base.tolist()}, "
                f"lever={self.lever}, pivot={self.pivot.tolist()})")


def _grown(zone: Zone, grow: float, center: np.ndarray | None = None) -> Barrier:
    c = zone.center if center is None else center
    if isinstance(zone, SphereZone):
        return Sphere(c, zone.radius + grow)
    if isinstance(zone, CylinderZone):
        return Cylinder(c, zone.axis, zone.radius + grow, zone.length + 2.0 * grow)
    raise ValueError(f"unsupported zone {zone!r}")  # pragma: no cover - only the two kinds


def tool_point_barriers(zones: Sequence[Zone], geometry: Mapping[str, Any] | None = None,
                        offsets: np.ndarray | None = None, margin: float = 0.0,
                        state_indices: Sequence[int] = (0, 1, 2)) -> list[Barrier]:
    """Barriers on the tip position keeping every checked tool point out of every zone.

    With ``geometry`` (an env's ``tool_point_geometry()``, see
    :class:`ssp_gym.safety.SafetyEnv`): shifted zones for the points at fixed offsets and
    :class:`ShaftPointBarrier` for the others, valid over the whole workspace and every yaw.
    Without it: the ``offsets`` ``(K, 3)`` of the current pose (default: the tip only), shifted
    vertically and grown by their horizontal part (points that only the yaw turns). Every
    barrier carries ``zone_index``, the position of its zone in ``zones``
    (:mod:`ssp_gym.wrappers.moving_zones` finds a moving zone's rows by it).
    """
    if margin < 0 or not np.isfinite(margin):
        raise ValueError(f"margin must be a non-negative number of metres, got {margin}")
    if geometry is None:
        off = None if offsets is None else np.asarray(offsets, dtype=np.float64)
        if off is not None and (off.ndim != 2 or off.shape[1] != 3):
            raise ValueError(f"tool point offsets must be (K, 3), got {off.shape}")
        return zone_barriers(zones, off, margin, state_indices)
    base = np.asarray(geometry["base"], dtype=np.float64)
    lever = np.asarray(geometry["lever"], dtype=np.float64)
    radius = np.asarray(geometry["radius"], dtype=np.float64)
    pivot = np.asarray(geometry["pivot"], dtype=np.float64)
    k = base.shape[0]
    if base.shape != (k, 3) or lever.shape != (k,) or radius.shape != (k,) or pivot.shape != (3,):
        raise ValueError("tool_point_geometry() must give base (K, 3), lever (K,), radius (K,) "
                         f"and pivot (3,), got {base.shape}, {lever.shape}, {radius.shape}, "
                         f"{pivot.shape}")
    if not (np.all(lever >= 0) and np.all(radius >= 0)):
        raise ValueError("tool_point_geometry(): lever and radius must be non-negative")
    out: list[Barrier] = []
    for i, zone in enumerate(zones):
        for b, lv, r in zip(base, lever, radius):
            grow = float(r) + margin
            if lv == 0.0:
                made = zone_barriers([zone], b[None], margin + float(r), state_indices,
                                     radii=np.zeros(1))
            else:
                made = [ShaftPointBarrier(_grown(zone, grow), b, float(lv), pivot,
                                          state_indices)]
            for bar in made:
                bar.zone_index = i
            out.extend(made)
    return out
