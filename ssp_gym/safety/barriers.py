"""Barrier functions ``b(s)`` with value, analytic gradient and Hessian.

A barrier describes a safe set ``{s : b(s) >= 0}``. Every barrier here acts on a selectable slice
of the state (``state_indices``; the tool position, the first three entries of the 6-D pose, by
default) and returns derivatives with respect to the *full* state, zero outside the slice, so the
CBF rows of :mod:`ssp_gym.safety.cbf` can use them directly.

Shapes: one state ``(n,)`` gives a scalar value, a gradient ``(n,)`` and a Hessian ``(n, n)``;
a batch ``(N, n)`` gives ``(N,)``, ``(N, n)`` and ``(N, n, n)``.

Adding your own barrier: subclass :class:`Barrier` and implement
:meth:`Barrier.local_value_gradient` on the sliced coordinates ``x`` of shape ``(N, k)``.
The Hessian (used by the robust rows) defaults to central finite differences of your gradient;
override :meth:`Barrier.local_hessian` (or :meth:`Barrier.local_all`) if you have it analytically.
The single-step filter calls :meth:`Barrier.point_all` once per barrier and step; several
barriers of one class can instead be evaluated together by returning a
:class:`StackedBarriers` from the class method :meth:`Barrier.stack` (as :class:`Sphere` does).

>>> import numpy as np
>>> from ssp_gym.safety import Barrier
>>> class HalfSpace(Barrier):
...     '''Safe where ``x[0] <= limit``.'''
...     def __init__(self, limit, state_indices=(0, 1, 2)):
...         super().__init__(state_indices)
...         self.limit = float(limit)
...     def local_value_gradient(self, x):
...         grad = np.zeros_like(x)
...         grad[:, 0] = -1.0
...         return self.limit - x[:, 0], grad
>>> float(HalfSpace(0.5).value(np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])))
0.3

Geometry: :class:`Sphere`, :class:`Cylinder` and :class:`Box` are no-go zones (safe = outside).
Their composite barriers are *under-approximations* of the exact "outside" test: ``value >= 0``
always implies the point is outside the zone (a property test checks this for the cylinder).
:class:`Union` groups zones; safe means outside every one of them. The filter gives each zone its
own QP row (the intersection of the per-zone safe sets is exactly "outside all", and each row keeps
its own smooth barrier, unlike a min over zones, which is not differentiable where zones overlap).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence

import numpy as np

__all__ = [
    "Barrier",
    "StackedBarriers",
    "Sphere",
    "Cylinder",
    "Box",
    "Union",
    "HighOrderBarrier",
    "smooth_max",
    "flatten_barriers",
]

ArrayLike = np.ndarray | Sequence[float]


def _vector(name: str, value: ArrayLike, size: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        want = f"shape ({size},)" if size is not None else "a 1-D array"
        raise ValueError(f"{name} must be {want}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return v


class StackedBarriers:
    """Several barriers of one kind on the same state slice, evaluated in one numpy pass.

    What :meth:`Barrier.stack` returns; the single-step filter evaluates the rows of those
    barriers with it instead of one :meth:`Barrier.point_all` call each (same mathematics).
    ``hessian`` ``(q, k, k)`` is constant; so is ``gradient`` ``(q, k)`` when it is not ``None``
    (then :meth:`values_gradients` returns ``None`` for the gradients).
    """

    hessian: np.ndarray
    gradient: np.ndarray | None = None

    def values_gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Values ``(q,)`` and gradients ``(q, k)`` (or ``None`` if constant) at ``x (k,)``."""
        raise NotImplementedError


class Barrier(ABC):
    """Base class of all barrier functions (safe set ``b(s) >= 0``).

    Parameters
    ----------
    state_indices:
        Which entries of the state the barrier reads (``(0, 1, 2)``: the position).
    behavioural:
        ``False`` for a spatial barrier (a no-go zone: never relaxed by the filter), ``True`` for
        a behavioural one such as the task-space barrier (relaxed first when the QP is infeasible).
    """

    behavioural: bool = False

    def __init__(self, state_indices: Sequence[int] = (0, 1, 2), behavioural: bool = False):
        idx = np.asarray(state_indices, dtype=int)
        if idx.ndim != 1 or idx.size == 0 or np.any(idx < 0) or np.unique(idx).size != idx.size:
            raise ValueError(
                f"state_indices must be distinct non-negative integers, got {state_indices}"
            )
        self.state_indices: tuple[int, ...] = tuple(int(i) for i in idx)
        self._idx = idx
        self.behavioural = bool(behavioural)

    # --- what a subclass implements (on sliced coordinates x of shape (N, k)) ---------------
    @abstractmethod
    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Value ``(N,)`` and gradient ``(N, k)`` on the sliced coordinates ``x`` ``(N, k)``."""

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        """Hessian ``(N, k, k)``; default: central differences of the analytic gradient."""
        n, k = x.shape
        step = 1e-6 * np.maximum(1.0, np.abs(x))
        hess = np.empty((n, k, k))
        for j in range(k):
            xp = x.copy()
            xm = x.copy()
            xp[:, j] += step[:, j]
            xm[:, j] -= step[:, j]
            gp = self.local_value_gradient(xp)[1]
            gm = self.local_value_gradient(xm)[1]
            hess[:, :, j] = (gp - gm) / (2.0 * step[:, j : j + 1])
        return 0.5 * (hess + np.swapaxes(hess, 1, 2))

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, gradient and Hessian on the sliced coordinates in one call."""
        v, g = self.local_value_gradient(x)
        return v, g, self.local_hessian(x)

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Value, gradient ``(k,)`` and Hessian ``(k, k)`` at one sliced point ``x (k,)``.

        The single-step filter's hot path; built-in barriers override it with a version that
        makes few numpy calls. The default goes through :meth:`local_all`.
        """
        v, g, h = self.local_all(x[None])
        return float(v[0]), g[0], h[0]

    @classmethod
    def stack(cls, barriers: Sequence[Barrier]) -> StackedBarriers | None:
        """``barriers`` (instances of this class on the same ``state_indices``) as one
        :class:`StackedBarriers`, or ``None``: the default, they are evaluated one by one."""
        return None

    # --- public API on full states -------------------------------------------------------------
    def _slice(self, s: np.ndarray) -> tuple[np.ndarray, bool]:
        s = np.asarray(s, dtype=float)
        single = s.ndim == 1
        if s.ndim not in (1, 2):
            raise ValueError(f"state must have shape (n,) or (N, n), got {s.shape}")
        s2 = s[None, :] if single else s
        if s2.shape[1] <= self._idx.max():
            raise ValueError(
                f"state has {s2.shape[1]} entries but the barrier reads indices "
                f"{self.state_indices}; pass the full state or change state_indices"
            )
        if not np.all(np.isfinite(s2)):
            raise ValueError("state contains NaN or inf")
        return s2, single

    def value(self, s: ArrayLike) -> np.ndarray:
        """``b(s)``: a scalar (as a 0-d array) for ``(n,)``, ``(N,)`` for ``(N, n)``."""
        s2, single = self._slice(np.asarray(s))
        v = self.local_value_gradient(s2[:, self._idx])[0]
        return v[0] if single else v

    def gradient(self, s: ArrayLike) -> np.ndarray:
        """``db/ds`` with respect to the full state (zero outside ``state_indices``)."""
        s2, single = self._slice(np.asarray(s))
        g = np.zeros_like(s2)
        g[:, self._idx] = self.local_value_gradient(s2[:, self._idx])[1]
        return g[0] if single else g

    def hessian(self, s: ArrayLike) -> np.ndarray:
        """``d2b/ds2`` with respect to the full state (zero outside ``state_indices``)."""
        s2, single = self._slice(np.asarray(s))
        n = s2.shape[1]
        h = np.zeros((s2.shape[0], n, n))
        h[:, self._idx[:, None], self._idx[None, :]] = self.local_hessian(s2[:, self._idx])
        return h[0] if single else h

    def evaluate(self, s: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value ``(N,)``, full gradient ``(N, n)`` and full Hessian ``(N, n, n)`` of a batch."""
        s2, _ = self._slice(np.asarray(s))
        n = s2.shape[1]
        v, gl, hl = self.local_all(s2[:, self._idx])
        g = np.zeros_like(s2)
        g[:, self._idx] = gl
        h = np.zeros((s2.shape[0], n, n))
        h[:, self._idx[:, None], self._idx[None, :]] = hl
        return v, g, h

    def __iter__(self) -> Iterator[Barrier]:
        yield self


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
        self.center = _vector("center", center, len(self.state_indices))
        self.radius = _positive("radius", radius)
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

    def _point_floats3(self, x0: float, x1: float, x2: float) -> tuple[float, tuple, tuple]:
        """:meth:`point_all` of a 3-D sphere at a point given as three floats, in floats."""
        c0, c1, c2 = self._center_t
        w0, w1, w2 = x0 - c0, x1 - c1, x2 - c2
        val = (w0 * w0 + w1 * w1 + w2 * w2) - self.radius**2
        return val, (2.0 * w0, 2.0 * w1, 2.0 * w2), _HESS_2I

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
        self.center = _vector("center", center, 3)
        ax = _vector("axis", axis, 3)
        norm = float(np.linalg.norm(ax))
        if norm < 1e-12:
            raise ValueError("axis must be a non-zero vector")
        self.axis = ax / norm
        self.radius = _positive("radius", radius)
        self.length = _positive("length", length)
        scale = min(self.radius, 0.5 * self.length)
        self.smoothing = _positive("smoothing", scale if smoothing is None else smoothing)
        self.eps = _positive("eps", 1e-3 * scale if eps is None else eps)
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

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        # (two small arrays are made at the end: numpy calls dominate at this size)
        val, g, h = self._point_floats3(*x.tolist())
        return val, np.array(g), np.array(h)

    def _point_floats3(self, x0: float, x1: float, x2: float) -> tuple[float, tuple, tuple]:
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
        self.center = _vector("center", center, k)
        self.half_sizes = _vector("half_sizes", half_sizes, k)
        if np.any(self.half_sizes <= 0):
            raise ValueError(f"half_sizes must be positive, got {self.half_sizes}")
        scale = float(self.half_sizes.min())
        self.smoothing = _positive("smoothing", scale if smoothing is None else smoothing)
        self.eps = _positive("eps", 1e-3 * scale if eps is None else eps)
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


class Union:
    """Several no-go zones; safe means outside every one of them.

    The filter gives each zone its own CBF row (iterate a ``Union`` to get them); ``value`` is the
    exact but non-smooth ``min`` over the zones, for reporting.

    >>> import numpy as np
    >>> zones = Union(Sphere([0, 0, 0], 0.1), Sphere([0.15, 0, 0], 0.1))
    >>> len(list(zones))
    2
    >>> float(zones.value(np.array([0.5, 0.0, 0.0]))) > 0
    True
    """

    def __init__(self, *zones: Barrier | Union):
        flat = flatten_barriers(zones)
        if not flat:
            raise ValueError("a Union needs at least one zone")
        self.zones: list[Barrier] = flat

    def __iter__(self) -> Iterator[Barrier]:
        return iter(self.zones)

    def __len__(self) -> int:
        return len(self.zones)

    def value(self, s: ArrayLike) -> np.ndarray:
        """``min`` over the zones of their barrier values."""
        return np.min(np.stack([z.value(s) for z in self.zones]), axis=0)


def flatten_barriers(items: Barrier | Union | Sequence[Barrier | Union]) -> list[Barrier]:
    """Flatten barriers, unions and nested sequences into a list of barriers."""
    if isinstance(items, Barrier):
        return [items]
    out: list[Barrier] = []
    for it in items:
        if isinstance(it, Barrier):
            out.append(it)
        elif isinstance(it, Union):
            out.extend(it.zones)
        elif isinstance(it, (list, tuple)):
            out.extend(flatten_barriers(it))
        else:
            raise ValueError(f"expected a Barrier or Union, got {type(it).__name__}")
    return out


class HighOrderBarrier(Barrier):
    """Relative-degree-2 extension ``psi(s) = grad b(p) . v + alpha b(p)`` of a position barrier.

    For a double integrator (state ``[p, v]``, action = acceleration) a position barrier has no
    direct dependence on the action (``L_g b = 0``). ``psi >= 0`` kept invariant by the CBF
    condition gives ``db/dt + alpha b >= 0`` and hence ``b >= 0`` (a high-order CBF) provided
    the start has ``psi >= 0`` and ``b >= 0``.

    Parameters
    ----------
    base:
        The position barrier (its ``state_indices`` are the position entries).
    velocity_indices:
        Where ``dp/dt`` sits in the state.
    alpha:
        Class-K gain of the inner condition (1/s).

    >>> import numpy as np
    >>> hob = HighOrderBarrier(Sphere([0, 0, 0], 0.5), velocity_indices=(3, 4, 5), alpha=2.0)
    >>> float(hob.value(np.array([1.0, 0, 0, -1.0, 0, 0])))  # 2*1*(-1) + 2*0.75
    -0.5
    """

    def __init__(self, base: Barrier, velocity_indices: Sequence[int], alpha: float):
        pos = base.state_indices
        vel = tuple(int(i) for i in velocity_indices)
        if len(vel) != len(pos):
            raise ValueError(
                f"velocity_indices {vel} must have as many entries as the base barrier's "
                f"state_indices {pos}"
            )
        super().__init__(pos + vel, behavioural=base.behavioural)
        self.base = base
        self.alpha = _positive("alpha", alpha)
        self._k = len(pos)

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = self._k
        p, v = x[:, :k], x[:, k:]
        b, gb, hb = self.base.local_all(p)
        val = np.einsum("ij,ij->i", gb, v) + self.alpha * b
        grad = np.concatenate([np.einsum("ijk,ij->ik", hb, v) + self.alpha * gb, gb], axis=1)
        return val, grad
