"""Geometric barriers: no-go zones (safe = outside) and half-spaces.

:class:`Sphere`, :class:`Cylinder` and :class:`Box` are no-go zones. Their composite barriers
are *under-approximations* of the exact "outside" test: ``value >= 0`` always implies the point
is outside the zone (a property test checks this for the cylinder). :class:`HalfSpace` is the
side of a plane (the workspace walls of the PSM envs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ssp_gym import kernels
from ssp_gym.safety.barriers import (
    ArrayLike,
    Barrier,
    StackedBarriers,
    check_positive,
    check_vector,
)

__all__ = ["Sphere", "Cylinder", "Box", "HalfSpace", "smooth_max"]


# ---------------------------------------------------------------------------------------------
# Smooth under-approximations of |z|, the norm and max(a, b)
# ---------------------------------------------------------------------------------------------


def _smooth_abs(z: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """C1 ``n(z) <= |z|``, exact for ``|z| >= eps``; returns ``n, n', n''``.

    Inside ``|z| < eps``: ``n = 3 z^2 / (2 eps) - z^4 / (2 eps^3)`` (``|z| - n = eps t (1 - t)^2
    (t + 2) / 2 >= 0`` with ``t = |z| / eps``), so the surface is not shifted at all.
    """
    az = np.abs(z)
    inside = az < eps
    z2 = z * z
    n = np.where(inside, 1.5 * z2 / eps - 0.5 * z2 * z2 / eps**3, az)
    d1 = np.where(inside, 3.0 * z / eps - 2.0 * z2 * z / eps**3, np.sign(z))
    d2 = np.where(inside, 3.0 / eps - 6.0 * z2 / eps**3, 0.0)
    return n, d1, d2


def smooth_max(
    a: np.ndarray, b: np.ndarray, width: float, method: str = "quartic"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """C1 under-approximation ``m(a, b) <= max(a, b)`` and its derivatives.

    Returns ``m, dm/da, dm/db, c`` where the second derivatives are ``m_aa = m_bb = c`` and
    ``m_ab = -c``.

    ``method="quartic"`` (default): ``m = (a + b)/2 + q(a - b)`` with ``q(d) = |d|/2`` for
    ``|d| >= width`` and ``q(d) = 3 d^2 / (4 w) - d^4 / (4 w^3)`` inside. ``q(d) <= |d|/2``
    (the gap is ``w t (1 - t)^2 (t + 2) / 4``, ``t = |d|/w``), so ``m <= max``; ``m`` is *exact*
    outside the band ``|a - b| < width`` and at ``a = b``: no conservatism away from the edge.

    ``method="logsumexp"``: ``w log(exp(a/w) + exp(b/w)) - w log 2``; the log-sum-exp is
    ``>= max`` so the ``log 2`` shift is what makes it an under-approximation (it shifts the whole
    surface inwards by up to ``w log 2``).

    >>> m, *_ = smooth_max(np.array([0.3]), np.array([-0.2]), width=0.1)
    >>> float(m[0])
    0.3
    """
    if method == "quartic":
        d = a - b
        ad = np.abs(d)
        inside = ad < width
        w = width
        q1 = np.where(inside, 1.5 * d / w - d**3 / w**3, 0.5 * np.sign(d))
        q = np.where(inside, 0.75 * d * d / w - d**4 / (4 * w**3), 0.5 * ad)
        c = np.where(inside, 1.5 / w - 3.0 * d * d / w**3, 0.0)
        return 0.5 * (a + b) + q, 0.5 + q1, 0.5 - q1, c
    if method == "logsumexp":
        mx = np.maximum(a, b)
        ea = np.exp((a - mx) / width)
        eb = np.exp((b - mx) / width)
        tot = ea + eb
        m = mx + width * np.log(tot) - width * np.log(2.0)
        sa = ea / tot
        sb = eb / tot
        return m, sa, sb, sa * sb / width
    raise ValueError(f"method must be 'quartic' or 'logsumexp', got {method!r}")


def _combine(
    va: np.ndarray,
    ga: np.ndarray,
    ha: np.ndarray,
    vb: np.ndarray,
    gb: np.ndarray,
    hb: np.ndarray,
    width: float,
    method: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth max of two barriers with the chain rule for gradient and Hessian."""
    m, ma, mb, c = smooth_max(va, vb, width, method)
    g = ma[:, None] * ga + mb[:, None] * gb
    dg = ga - gb
    h = (
        ma[:, None, None] * ha
        + mb[:, None, None] * hb
        + c[:, None, None] * dg[:, :, None] * dg[:, None, :]
    )
    return m, g, h


# ---------------------------------------------------------------------------------------------
# Zones
# ---------------------------------------------------------------------------------------------


_HESS_2I = ((2.0, 0.0, 0.0), (0.0, 2.0, 0.0), (0.0, 0.0, 2.0))


class Sphere(Barrier):
    """Outside a sphere: ``b(x) = ||x - c||^2 - r^2`` (the paper's form).

    >>> import numpy as np
    >>> sph = Sphere(center=[0.0, 0.0, 0.0], radius=0.5)
    >>> float(sph.value(np.array([1.0, 0.0, 0.0])))
    0.75
    >>> sph.gradient(np.array([1.0, 0.0, 0.0])).tolist()
    [2.0, 0.0, 0.0]
    """

    def __init__(
        self,
        center: ArrayLike,
        radius: float,
        state_indices: Sequence[int] = (0, 1, 2),
    ):
        super().__init__(state_indices)
        self.center = check_vector("center", center, len(self.state_indices))
        self.radius = check_positive("radius", radius)
        self._hess = 2.0 * np.eye(len(self.state_indices))
        self._hess.setflags(write=False)
        self._center_t = tuple(self.center.tolist())

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = x - self.center
        return np.einsum("ij,ij->i", w, w) - self.radius**2, 2.0 * w

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        k = x.shape[1]
        return np.broadcast_to(2.0 * np.eye(k), (x.shape[0], k, k)).copy()

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v, g = self.local_value_gradient(x)
        return v, g, self.local_hessian(x)

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        w = x - self.center
        return float(w @ w) - self.radius**2, 2.0 * w, self._hess

    def point_floats3(self, x0: float, x1: float, x2: float) -> tuple[float, tuple, tuple]:
        """:meth:`point_all` of a 3-D sphere at a point given as three floats, in floats."""
        c0, c1, c2 = self._center_t
        w0, w1, w2 = x0 - c0, x1 - c1, x2 - c2
        val = (w0 * w0 + w1 * w1 + w2 * w2) - self.radius**2
        return val, (2.0 * w0, 2.0 * w1, 2.0 * w2), _HESS_2I

    center_gradient_is_minus_gradient = True  # b = ||x - c||^2 - r^2

    def zone_center(self) -> np.ndarray | None:
        """The sphere's centre (it translates with its zone, :mod:`ssp_gym.safety.motion`)."""
        return self.center

    def set_zone_center(self, center: np.ndarray) -> None:
        """Move the sphere to ``center`` (the caller checked it: finite, the slice's size)."""
        self.center = np.array(center, dtype=np.float64)
        self._center_t = tuple(self.center.tolist())

    def jit_point_params(self) -> tuple[int, np.ndarray] | None:
        """Kind and parameter row of the compiled point kernel (:mod:`ssp_gym.kernels`),
        for a plain 3-D sphere; ``None`` for a subclass (it may have changed the mathematics)."""
        if type(self) is not Sphere or len(self.state_indices) != 3:
            return None
        return kernels.sphere_params(self.center, self.radius)

    @classmethod
    def stack(cls, barriers: Sequence[Barrier]) -> StackedBarriers | None:
        # only plain spheres: a subclass may have changed the mathematics
        if not barriers or any(type(b) is not Sphere for b in barriers):
            return None
        return _StackedSpheres(barriers)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return f"Sphere(center={self.center.tolist()}, radius={self.radius})"


class _StackedSpheres(StackedBarriers):
    """``||x - c_i||^2 - r_i^2`` for several spheres at once (gradients ``2 (x - c_i)``)."""

    def __init__(self, spheres: Sequence[Sphere]) -> None:
        self.centers = np.array([s.center for s in spheres])
        self.r2 = np.array([s.radius**2 for s in spheres])
        k = self.centers.shape[1]
        self.hessian = np.broadcast_to(2.0 * np.eye(k), (len(spheres), k, k)).copy()

    def values_gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = x - self.centers
        return np.einsum("ij,ij->i", w, w) - self.r2, 2.0 * w


class Cylinder(Barrier):
    """Outside a finite cylinder (radial OR axial), as a smooth under-approximation.

    ``b_radial = n_eps(||(x - c) x v||) - r`` and ``b_axial = n_eps((x - c) . v) - l/2`` where
    ``n_eps(z) <= |z|`` is a C1 quartic smoothing inside ``|z| < eps``, exact outside (see
    ``_smooth_abs``); it smooths the norm on the axis and ``|.|`` on the mid-plane, so both
    components are ``<=`` their exact counterparts. They are combined by
    :func:`smooth_max`, which is ``<= max``. Hence ``value(x) >= 0`` implies the exact test
    ``max(dist_axis - r, |axial| - l/2) >= 0``: the point is outside.

    Parameters
    ----------
    center, axis, radius, length:
        Centre point on the axis, axis direction (normalised here; must be non-zero), radius and
        full length, in metres.
    smoothing:
        Width ``w`` of the smooth max band (metres). Default ``min(radius, length / 2)``:
        a wide band keeps the curvature (and so the robust margin) small, and the quartic
        smooth max costs at most ``0.043 w`` of conservatism, only near the rim.
    eps:
        Smoothing of the norm/abs near zero (metres). Default ``1e-3 * min(radius, length/2)``.
    method:
        ``"quartic"`` (exact outside the band) or ``"logsumexp"`` (paper-style, shifted by
        ``w log 2``); see :func:`smooth_max`.

    >>> import numpy as np
    >>> cyl = Cylinder(center=[0, 0, 0], axis=[0, 0, 1], radius=0.1, length=0.4)
    >>> round(float(cyl.value(np.array([0.3, 0.0, 0.0]))), 6)  # radially outside by 0.2
    0.2
    >>> bool(cyl.value(np.array([0.05, 0.0, 0.1])) < 0)  # inside
    True
    """

    def __init__(
        self,
        center: ArrayLike,
        axis: ArrayLike,
        radius: float,
        length: float,
        state_indices: Sequence[int] = (0, 1, 2),
        smoothing: float | None = None,
        eps: float | None = None,
        method: str = "quartic",
    ):
        super().__init__(state_indices)
        k = len(self.state_indices)
        if k != 3:
            raise ValueError(f"a cylinder needs 3 state_indices (a 3-D position), got {k}")
        self.center = check_vector("center", center, 3)
        ax = check_vector("axis", axis, 3)
        norm = float(np.linalg.norm(ax))
        if norm < 1e-12:
            raise ValueError("axis must be a non-zero vector")
        self.axis = ax / norm
        self.radius = check_positive("radius", radius)
        self.length = check_positive("length", length)
        scale = min(self.radius, 0.5 * self.length)
        self.smoothing = check_positive("smoothing", scale if smoothing is None else smoothing)
        self.eps = check_positive("eps", 1e-3 * scale if eps is None else eps)
        if method not in ("quartic", "logsumexp"):
            raise ValueError(f"method must be 'quartic' or 'logsumexp', got {method!r}")
        self.method = method
        self._proj = np.eye(3) - np.outer(self.axis, self.axis)
        self._vv = np.outer(self.axis, self.axis)
        self._axis_t = tuple(float(v) for v in self.axis)
        self._center_t = tuple(float(v) for v in self.center)

    def components(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """Radial and axial barriers with gradients and Hessians, on ``(N, 3)`` positions."""
        w = x - self.center
        z = w @ self.axis
        p = w - z[:, None] * self.axis
        rho2 = np.einsum("ij,ij->i", p, p)
        # smooth norm on the axis: the same C1 under-approximation as _smooth_abs, written in
        # rho^2 inside the eps-tube (a polynomial in p there, smooth through the axis)
        eps = self.eps
        inside = rho2 < eps * eps
        rho = np.sqrt(rho2)
        safe_rho = np.where(inside, 1.0, rho)
        nr = np.where(inside, 1.5 * rho2 / eps - 0.5 * rho2 * rho2 / eps**3, rho)
        c1 = np.where(inside, 3.0 / eps - 2.0 * rho2 / eps**3, 1.0 / safe_rho)
        c2 = np.where(inside, -4.0 / eps**3, -1.0 / safe_rho**3)
        vr = nr - self.radius
        gr = c1[:, None] * p
        hr = c1[:, None, None] * self._proj[None] + c2[:, None, None] * (
            p[:, :, None] * p[:, None, :]
        )
        az, daz, ddaz = _smooth_abs(z, self.eps)
        vz = az - 0.5 * self.length
        gz = daz[:, None] * self.axis
        hz = ddaz[:, None, None] * self._vv[None]
        return vr, gr, hr, vz, gz, hz

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vr, gr, hr, vz, gz, hz = self.components(x)
        return _combine(vr, gr, hr, vz, gz, hz, self.smoothing, self.method)

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, g, _ = self.local_all(x)
        return v, g

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self.local_all(x)[2]

    point_floats3_exact = True  # point_all is point_floats3 made into arrays

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        # (two small arrays are made at the end: numpy calls dominate at this size)
        val, g, h = self.point_floats3(*x.tolist())
        return val, np.array(g), np.array(h)

    def point_floats3(self, x0: float, x1: float, x2: float) -> tuple[float, tuple, tuple]:
        """Value, gradient and Hessian (nested tuples) at one point given as three floats."""
        # the same mathematics as components() + _combine(), in Python floats for one point
        v0, v1, v2 = self._axis_t
        c0, c1_, c2_ = self._center_t
        w0, w1, w2 = x0 - c0, x1 - c1_, x2 - c2_
        z = w0 * v0 + w1 * v1 + w2 * v2
        p0, p1, p2 = w0 - z * v0, w1 - z * v1, w2 - z * v2
        rho2 = p0 * p0 + p1 * p1 + p2 * p2
        eps = self.eps
        if rho2 < eps * eps:
            nr = 1.5 * rho2 / eps - 0.5 * rho2 * rho2 / eps**3
            c1 = 3.0 / eps - 2.0 * rho2 / eps**3
            c2 = -4.0 / eps**3
        else:
            rho = math.sqrt(rho2)
            nr, c1, c2 = rho, 1.0 / rho, -1.0 / (rho * rho2)
        az = abs(z)
        if az < eps:
            nz = 1.5 * z * z / eps - 0.5 * z**4 / eps**3
            dz = 3.0 * z / eps - 2.0 * z**3 / eps**3
            ddz = 3.0 / eps - 6.0 * z * z / eps**3
        else:
            nz, dz, ddz = az, math.copysign(1.0, z), 0.0
        a = nr - self.radius
        b = nz - 0.5 * self.length
        wd = self.smoothing
        if self.method == "quartic":
            d = a - b
            if abs(d) < wd:
                q = 0.75 * d * d / wd - d**4 / (4 * wd**3)
                q1 = 1.5 * d / wd - d**3 / wd**3
                cc = 1.5 / wd - 3.0 * d * d / wd**3
            else:
                q, q1, cc = 0.5 * abs(d), math.copysign(0.5, d), 0.0
            val, ma, mb = 0.5 * (a + b) + q, 0.5 + q1, 0.5 - q1
        else:
            mx = max(a, b)
            ea, eb = math.exp((a - mx) / wd), math.exp((b - mx) / wd)
            val = mx + wd * math.log(ea + eb) - wd * math.log(2.0)
            ma, mb = ea / (ea + eb), eb / (ea + eb)
            cc = ma * mb / wd
        # gradient ma * gr + mb * gz with gr = c1 p, gz = dz v; dg = gr - gz
        gr0, gr1, gr2 = c1 * p0, c1 * p1, c1 * p2
        gz0, gz1, gz2 = dz * v0, dz * v1, dz * v2
        d0, d1, d2 = gr0 - gz0, gr1 - gz1, gr2 - gz2
        # Hessian ma (c1 (I - v v^T) + c2 p p^T) + mb ddz v v^T + cc dg dg^T, entry by entry
        k1, k2, k3 = ma * c1, ma * c2, mb * ddz
        kv = k3 - k1  # the v v^T coefficient: -ma c1 (from I - v v^T) + mb ddz
        h00 = k1 + k2 * p0 * p0 + kv * v0 * v0 + cc * d0 * d0
        h11 = k1 + k2 * p1 * p1 + kv * v1 * v1 + cc * d1 * d1
        h22 = k1 + k2 * p2 * p2 + kv * v2 * v2 + cc * d2 * d2
        h01 = k2 * p0 * p1 + kv * v0 * v1 + cc * d0 * d1
        h02 = k2 * p0 * p2 + kv * v0 * v2 + cc * d0 * d2
        h12 = k2 * p1 * p2 + kv * v1 * v2 + cc * d1 * d2
        grad = (ma * gr0 + mb * gz0, ma * gr1 + mb * gz1, ma * gr2 + mb * gz2)
        hess = ((h00, h01, h02), (h01, h11, h12), (h02, h12, h22))
        return val, grad, hess

    center_gradient_is_minus_gradient = True  # both parts are functions of x - c

    def zone_center(self) -> np.ndarray | None:
        """The cylinder's centre (it translates with its zone; the axis keeps its direction)."""
        return self.center

    def set_zone_center(self, center: np.ndarray) -> None:
        """Move the cylinder to ``center`` (the caller checked it: finite, 3 entries)."""
        self.center = np.array(center, dtype=np.float64)
        self._center_t = tuple(self.center.tolist())

    def jit_point_params(self) -> tuple[int, np.ndarray] | None:
        """Kind and parameter row of the compiled point kernel (:mod:`ssp_gym.kernels`),
        for a plain cylinder; ``None`` for a subclass."""
        if type(self) is not Cylinder:
            return None
        return kernels.cylinder_params(self.center, self.axis, self.radius, self.length, self.eps,
                                    self.smoothing, self.method)

    def exact_outside(self, s: np.ndarray) -> np.ndarray:
        """The exact (non-smooth) test: ``True`` where the point is outside or on the surface."""
        s2, single = self._slice(np.asarray(s))
        w = s2[:, self._idx] - self.center
        z = w @ self.axis
        rho = np.linalg.norm(w - z[:, None] * self.axis, axis=1)
        out = (rho >= self.radius) | (np.abs(z) >= 0.5 * self.length)
        return out[0] if single else out

    def __repr__(self) -> str:
        return (
            f"Cylinder(center={self.center.tolist()}, axis={self.axis.tolist()}, "
            f"radius={self.radius}, length={self.length})"
        )


class Box(Barrier):
    """Outside an axis-aligned box ``|x_i - c_i| <= h_i`` (all i).

    ``b = smax(smax(n_eps(x_0 - c_0) - h_0, n_eps(x_1 - c_1) - h_1), n_eps(x_2 - c_2) - h_2)``:
    each term and each smooth max under-approximates, and the max is monotone, so the nesting does
    too: ``value >= 0`` implies the point is outside the box.

    >>> import numpy as np
    >>> box = Box(center=[0, 0, 0], half_sizes=[0.1, 0.1, 0.1])
    >>> round(float(box.value(np.array([0.5, 0.0, 0.0]))), 6)
    0.4
    """

    def __init__(
        self,
        center: ArrayLike,
        half_sizes: ArrayLike,
        state_indices: Sequence[int] = (0, 1, 2),
        smoothing: float | None = None,
        eps: float | None = None,
        method: str = "quartic",
    ):
        super().__init__(state_indices)
        k = len(self.state_indices)
        self.center = check_vector("center", center, k)
        self.half_sizes = check_vector("half_sizes", half_sizes, k)
        if np.any(self.half_sizes <= 0):
            raise ValueError(f"half_sizes must be positive, got {self.half_sizes}")
        scale = float(self.half_sizes.min())
        self.smoothing = check_positive("smoothing", scale if smoothing is None else smoothing)
        self.eps = check_positive("eps", 1e-3 * scale if eps is None else eps)
        if method not in ("quartic", "logsumexp"):
            raise ValueError(f"method must be 'quartic' or 'logsumexp', got {method!r}")
        self.method = method

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, k = x.shape
        a, da, dda = _smooth_abs(x - self.center, self.eps)
        vals = a - self.half_sizes
        eye = np.eye(k)
        v, g, h = vals[:, 0], da[:, 0:1] * eye[0], dda[:, 0, None, None] * np.outer(eye[0], eye[0])
        for i in range(1, k):
            gi = da[:, i : i + 1] * eye[i]
            hi = dda[:, i, None, None] * np.outer(eye[i], eye[i])
            v, g, h = _combine(v, g, h, vals[:, i], gi, hi, self.smoothing, self.method)
        return v, g, h

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, g, _ = self.local_all(x)
        return v, g

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self.local_all(x)[2]

    def __repr__(self) -> str:
        return f"Box(center={self.center.tolist()}, half_sizes={self.half_sizes.tolist()})"


class HalfSpace(Barrier):
    """``b(x) = n . (x - p)``: the side of a plane that ``n`` points to (linear, so convex).

    The PSM safety layer uses six of them for the workspace walls: the env clips its position
    target to the workspace box, so next to a wall the real motion is not the model's ``f + g a``;
    a wall row keeps the filter from planning a motion through it.

    >>> import numpy as np
    >>> float(HalfSpace([0.0, 0.0, 1.0], [0.0, 0.0, 0.01]).value(np.array([0.0, 0.0, 0.03])))
    0.02
    """

    def __init__(self, normal: Sequence[float], point: Sequence[float],
                 state_indices: Sequence[int] = (0, 1, 2)) -> None:
        super().__init__(state_indices)
        n = np.asarray(normal, dtype=np.float64)
        norm = float(np.linalg.norm(n))
        if n.shape != (len(self.state_indices),) or norm < 1e-12:
            raise ValueError(f"normal must be a non-zero vector of {len(self.state_indices)}")
        self.normal = n / norm
        self.point = np.asarray(point, dtype=np.float64)
        self.offset = float(self.normal @ self.point)
        self._zero_hess = np.zeros((n.size, n.size))
        self._zero_hess.setflags(write=False)

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (x - self.point) @ self.normal, np.broadcast_to(self.normal, x.shape).copy()

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        k = x.shape[1]
        return np.zeros((x.shape[0], k, k))

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v, g = self.local_value_gradient(x)
        return v, g, self.local_hessian(x)

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        # the filter's single-step hot path: one dot product, shared gradient and Hessian
        return float(self.normal @ x) - self.offset, self.normal, self._zero_hess

    @classmethod
    def stack(cls, barriers: Sequence[Barrier]) -> StackedBarriers | None:
        # only plain half-spaces: a subclass may have changed the mathematics
        if not barriers or any(type(b) is not HalfSpace for b in barriers):
            return None
        return _StackedHalfSpaces(barriers)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return f"HalfSpace(normal={self.normal.tolist()}, point={self.point.tolist()})"


class _StackedHalfSpaces(StackedBarriers):
    """``n_i . x - n_i . p_i`` for several half-spaces at once (constant gradients ``n_i``)."""

    def __init__(self, planes: Sequence[HalfSpace]) -> None:
        self.gradient = np.array([h.normal for h in planes])
        self.offsets = np.array([h.offset for h in planes])
        q, k = self.gradient.shape
        self.hessian = np.zeros((q, k, k))

    def values_gradients(self, x: np.ndarray) -> tuple[np.ndarray, None]:
        return self.gradient @ x - self.offsets, None
