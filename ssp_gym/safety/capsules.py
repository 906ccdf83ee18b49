"""Capsules: the exact distance between two instruments, with its gradient.

Two surgical instruments clash when their bodies touch. Each is modelled as a *chain of
capsules*: consecutive points ``P_0 .. P_n`` of its axis (for a PSM: the remote centre of
motion, the wrist-pitch point, the wrist-yaw point and the tip) and one radius per segment (a
capsule is a segment swept by a ball). Two capsules are apart exactly when the distance between
their axis segments exceeds the sum of their radii, so the *margin* of a pair is

    ``h_ij = dist(seg_i^a, seg_j^b) - r_i^a - r_j^b - clearance``,

and the instruments are apart by at least ``clearance`` exactly when every ``h_ij >= 0``. A
safety filter enforces one barrier row per pair (as it does one row per zone).

**Segment-segment distance.** ``dist([p0, p1], [q0, q1])`` is the minimum of
``|p0 + s d1 - q0 - t d2|`` (``d1 = p1 - p0``, ``d2 = q1 - q0``) over ``(s, t)`` in
``[0, 1]^2``, a convex quadratic programme in two variables. It is solved in closed form as in
Ericson (Real-Time Collision Detection, 2005, sec. 5.1.9): the lines' closest parameter ``s``
clamped to ``[0, 1]``, then ``t`` for that ``s``, clamped, and ``s`` recomputed for a clamped
``t``. The degenerate cases:

* a segment of zero length (below ``LENGTH_TOL``) is a point: its parameter is 1/2, so that
  its two ends share the gradient equally (moving one end alone is not differentiable there);
* *parallel* segments (``|d1 x d2|^2 <= PARALLEL_TOL |d1|^2 |d2|^2``, the cross product
  computed directly: ``|d1|^2 |d2|^2 - (d1 . d2)^2`` is all rounding error there) have a
  whole interval of minimisers where they overlap; ``s`` is then the **midpoint of the
  overlap** of ``q``'s projection onto ``p`` (or the nearer end of ``p`` when they do not
  overlap), and ``t`` the projection of that point, which is exact.

**Gradient.** The distance is a minimum over a set that does not depend on the endpoints, so by
Danskin's theorem, wherever the minimiser ``(s, t)`` is unique and the distance positive, its
gradient is the partial gradient at the minimiser: with ``n = (c_p - c_q) / |c_p - c_q|`` the
unit vector between the closest points,

    ``dd/dp0 = (1 - s) n``, ``dd/dp1 = s n``, ``dd/dq0 = -(1 - t) n``, ``dd/dq1 = -t n``.

For parallel overlapping segments the minimiser is not unique and the distance is not
differentiable in the separate endpoints (tilting one segment brings one end closer and the
other further): the midpoint choice returns the average of the gradients at the ends of the
overlap, an element of Clarke's generalised gradient, and *exact* for every motion that keeps
the segments parallel (a translation gives ``n``, the gradient of the distance between the two
lines). Where the segments touch (distance below ``DISTANCE_TOL``) the distance has a kink; the
returned ``n`` is then the lines' common normal ``d1 x d2`` (or, for parallel segments, a fixed
perpendicular of ``d1``): a direction along which the distance grows at unit rate, so a barrier
built on it pushes the instruments apart rather than stalling on a zero gradient.

**Instruments through a remote centre of motion.** :class:`RCMInstrument` gives the chain of a
PSM-like instrument as a function of its tip position alone (the state of a position model),
with the Jacobians of the chain points, so the margins' gradients with respect to both arms'
states follow by the chain rule (:func:`instrument_margins`). Where a chain point is only known
to lie within a ball of radius ``rho`` around its model, the capsules touching it are grown by
``rho`` (every point of the true segment is within ``rho`` of the modelled one, the segment
being the convex combination of its ends), so ``h >= 0`` for the model implies it for the real
instrument.

Numpy (the margins alone compiled where numba is available); leading batch dimensions
broadcast everywhere.

>>> import numpy as np
>>> d = segment_distance(np.array([0.0, 0, 0]), np.array([1.0, 0, 0]),
...                      np.array([0.5, 1, -1]), np.array([0.5, 1, 1]))
>>> float(d.distance), float(d.s), float(d.t)
(1.0, 0.5, 0.5)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ssp_gym import kernels

__all__ = [
    "DISTANCE_TOL",
    "LENGTH_TOL",
    "PARALLEL_TOL",
    "CapsuleMargins",
    "InstrumentMargins",
    "RCMInstrument",
    "SegmentDistance",
    "capsule_margin_values",
    "capsule_margins",
    "instrument_margins",
    "segment_distance",
    "segment_distance_gradient",
]

#: Segments shorter than this (metres) are points.
LENGTH_TOL = 1e-12
#: Segments whose squared sine of the angle between them is below this are parallel (an angle
#: under 1e-10 rad: the overlap's midpoint is then within 1e-10 times the segments' length of
#: the exact minimiser's distance; above it the closed form is accurate).
PARALLEL_TOL = 1e-20
#: Closest points nearer than this (metres) count as touching (the kink of the distance).
DISTANCE_TOL = 1e-12


class SegmentDistance(NamedTuple):
    """Distance between two segments and where it is attained.

    Attributes:
        distance: ``(...)`` metres.
        s: ``(...)`` parameter of the closest point on the first segment, ``p0 + s (p1 - p0)``.
        t: ``(...)`` parameter of the closest point on the second segment.
        normal: ``(..., 3)`` unit vector from the second segment's closest point to the
            first's (see the module docstring where they touch).
    """

    distance: np.ndarray
    s: np.ndarray
    t: np.ndarray
    normal: np.ndarray


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", x, y)


def _any_perpendicular(d: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each ``d`` (``(..., 3)``; any unit vector where d = 0)."""
    axis = np.where(np.abs(d[..., :1]) <= np.abs(d[..., 1:2]), [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    perp = np.cross(d, axis)
    norm = np.linalg.norm(perp, axis=-1, keepdims=True)
    return np.where(norm > 0.0, perp / np.where(norm > 0.0, norm, 1.0), [0.0, 0.0, 1.0])


def segment_distance(p0: Any, p1: Any, q0: Any, q1: Any) -> SegmentDistance:
    """Exact distance between segments ``[p0, p1]`` and ``[q0, q1]`` (``(..., 3)`` each,
    broadcast), the closest parameters and the unit normal (see the module docstring)."""
    p0, p1, q0, q1 = (np.asarray(v, dtype=np.float64) for v in (p0, p1, q0, q1))
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    b = _dot(d1, d2)
    c = _dot(d1, r)
    f = _dot(d2, r)
    p_point = a <= LENGTH_TOL**2
    q_point = e <= LENGTH_TOL**2
    a_safe = np.where(p_point, 1.0, a)
    e_safe = np.where(q_point, 1.0, e)
    # |d1 x d2|^2 = a e - b^2, computed from the cross product: accurate for (nearly) parallel
    # segments, where a e - b^2 is all rounding error.
    common = np.cross(d1, d2)
    denom = _dot(common, common)
    parallel = denom <= PARALLEL_TOL * a * e
    # Lines' closest parameter on p, clamped; for parallel segments the overlap's midpoint.
    s_line = np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0.0, 1.0)
    s_q0 = -c / a_safe
    s_q1 = (b - c) / a_safe
    lo = np.maximum(0.0, np.minimum(s_q0, s_q1))
    hi = np.minimum(1.0, np.maximum(s_q0, s_q1))
    s = np.where(parallel, np.clip(0.5 * (lo + hi), 0.0, 1.0), s_line)
    s = np.where(p_point, 0.5, s)
    # t for that s, clamped; s recomputed where t was clamped.
    t_free = (b * s + f) / e_safe
    t = np.clip(t_free, 0.0, 1.0)
    s = np.where(p_point, 0.5, np.where(
        t_free < 0.0, np.clip(-c / a_safe, 0.0, 1.0),
        np.where(t_free > 1.0, np.clip((b - c) / a_safe, 0.0, 1.0), s)))
    t = np.where(q_point, 0.5, t)
    s = np.where(q_point & ~p_point, np.clip(-c / a_safe, 0.0, 1.0), s)
    diff = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    dist = np.linalg.norm(diff, axis=-1)
    touching = dist <= DISTANCE_TOL
    normal = diff / np.where(touching, 1.0, dist)[..., None]
    if np.any(touching):
        cn = np.sqrt(denom)[..., None]
        fallback = np.where(~parallel[..., None], common / np.where(cn > 0.0, cn, 1.0),
                            _any_perpendicular(np.where(p_point[..., None], d2, d1)))
        normal = np.where(touching[..., None], fallback, normal)
    return SegmentDistance(dist, s, t, normal)


def segment_distance_gradient(p0: Any, p1: Any, q0: Any, q1: Any
                              ) -> tuple[SegmentDistance, np.ndarray]:
    """:func:`segment_distance` and its gradient ``(..., 4, 3)`` with respect to ``p0, p1,
    q0, q1`` (rows in that order; Danskin's theorem, see the module docstring)."""
    res = segment_distance(p0, p1, q0, q1)
    n = res.normal
    s = res.s[..., None]
    t = res.t[..., None]
    grad = np.stack(((1.0 - s) * n, s * n, -(1.0 - t) * n, -t * n), axis=-2)
    return res, grad


class CapsuleMargins(NamedTuple):
    """Margins of every capsule pair of two chains and their gradients.

    Attributes:
        values: ``(..., Na, Nb)`` ``h_ij`` in metres (``+inf`` for exempt pairs).
        grad_a: ``(..., Na, Nb, Na + 1, 3)`` ``dh_ij / dP_k^a`` for every point of chain a.
        grad_b: ``(..., Na, Nb, Nb + 1, 3)`` the same for chain b.
    """

    values: np.ndarray
    grad_a: np.ndarray
    grad_b: np.ndarray


def _chain(points: Any, radii: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64)
    rad = np.asarray(radii, dtype=np.float64)
    if pts.ndim < 2 or pts.shape[-1] != 3 or pts.shape[-2] < 2:
        raise ValueError(f"{name} must be a chain of points (..., K >= 2, 3), got shape "
                         f"{pts.shape}")
    if rad.shape != (pts.shape[-2] - 1,) or not np.all(np.isfinite(rad)) or np.any(rad < 0):
        raise ValueError(f"{name} radii must be {pts.shape[-2] - 1} finite non-negative "
                         f"numbers (one per segment), got {rad!r}")
    return pts, rad


def _exempt_mask(exempt: Any, na: int, nb: int) -> np.ndarray:
    mask = np.asarray(exempt, dtype=bool)
    if mask.shape != (na, nb):
        raise ValueError(f"exempt must be a ({na}, {nb}) bool mask, got shape {mask.shape}")
    return mask


def capsule_margin_values(chain_a: Any, radii_a: Any, chain_b: Any, radii_b: Any,
                          clearance: float = 0.0, exempt: Any = None) -> np.ndarray:
    """The values ``(..., Na, Nb)`` of :func:`capsule_margins` alone (no gradients: what a
    collision check needs); compiled (:func:`ssp_gym.kernels.capsule_values`, the same rules
    in scalars) where numba is available and both chains have the same batch shape."""
    pa, ra = _chain(chain_a, radii_a, "chain_a")
    pb, rb = _chain(chain_b, radii_b, "chain_b")
    if kernels.JIT_ENABLED and pa.shape[:-2] == pb.shape[:-2]:
        mask = (np.zeros((ra.size, rb.size), bool) if exempt is None
                else _exempt_mask(exempt, ra.size, rb.size))
        batch = pa.shape[:-2]
        flat_a = np.ascontiguousarray(pa.reshape(-1, *pa.shape[-2:]))
        flat_b = np.ascontiguousarray(pb.reshape(-1, *pb.shape[-2:]))
        out = np.empty((flat_a.shape[0], ra.size, rb.size))
        kernels.capsule_values(flat_a, ra, flat_b, rb, float(clearance), mask, out)
        return out.reshape(*batch, ra.size, rb.size)
    dist = segment_distance(pa[..., :-1, None, :], pa[..., 1:, None, :],
                            pb[..., None, :-1, :], pb[..., None, 1:, :]).distance
    values = dist - ra[:, None] - rb[None, :] - float(clearance)
    if exempt is not None:
        values = np.where(_exempt_mask(exempt, ra.size, rb.size), np.inf, values)
    return values


def capsule_margins(chain_a: Any, radii_a: Any, chain_b: Any, radii_b: Any,
                    clearance: float = 0.0, exempt: Any = None) -> CapsuleMargins:
    """Margins ``h_ij = dist(seg_i^a, seg_j^b) - r_i^a - r_j^b - clearance`` of every segment
    pair of two capsule chains, with their gradients with respect to every chain point.

    Args:
        chain_a: ``(..., Na + 1, 3)`` consecutive axis points of the first chain (segment ``i``
            runs from point ``i`` to point ``i + 1``).
        radii_a: ``(Na,)`` capsule radius of each segment, metres.
        chain_b: ``(..., Nb + 1, 3)``, same batch shape.
        radii_b: ``(Nb,)``.
        clearance: the required gap, metres (subtracted from every margin).
        exempt: optional ``(Na, Nb)`` bool mask of pairs not checked (value ``+inf``, zero
            gradient).
    """
    pa, ra = _chain(chain_a, radii_a, "chain_a")
    pb, rb = _chain(chain_b, radii_b, "chain_b")
    na, nb = ra.size, rb.size
    res, grad = segment_distance_gradient(
        pa[..., :-1, None, :], pa[..., 1:, None, :], pb[..., None, :-1, :], pb[..., None, 1:, :])
    values = res.distance - ra[:, None] - rb[None, :] - float(clearance)
    batch = values.shape[:-2]
    grad_a = np.zeros((*batch, na, nb, na + 1, 3))
    grad_b = np.zeros((*batch, na, nb, nb + 1, 3))
    for i in range(na):  # three segments per PSM: a loop over the chain, not over data
        grad_a[..., i, :, i, :] = grad[..., i, :, 0, :]
        grad_a[..., i, :, i + 1, :] = grad[..., i, :, 1, :]
    for j in range(nb):
        grad_b[..., :, j, j, :] = grad[..., :, j, 2, :]
        grad_b[..., :, j, j + 1, :] = grad[..., :, j, 3, :]
    if exempt is not None:
        mask = _exempt_mask(exempt, na, nb)
        values = np.where(mask, np.inf, values)
        grad_a = np.where(mask[..., None, None], 0.0, grad_a)
        grad_b = np.where(mask[..., None, None], 0.0, grad_b)
    return CapsuleMargins(values, grad_a, grad_b)


@dataclass(frozen=True)
class RCMInstrument:
    """A PSM-like instrument as a chain of three capsules, given its tip position.

    The chain is ``[rcm, wrist-pitch point, wrist-yaw point, tip]``: the shaft runs from the
    remote centre of motion (fixed) to the wrist-pitch point, the wrist from there to the
    wrist-yaw point, the jaws from there to the tip. With the tool held pointing down (roll and
    pitch fixed) the wrist-yaw point is the tip plus ``yaw_offset``; the wrist-pitch point is
    modelled as ``tip + pitch_offset + pitch_lever (e_z + v / |v|) / 2`` with ``v =
    pitch_pivot - tip`` and lies within ``pitch_radius`` of that model for every yaw (the
    tool-point geometry an SSP env publishes, see ``tool_point_geometry()``; the PSM's pitch
    point turns with the yaw, which a position state does not know). The shaft and wrist
    capsules are therefore grown by ``pitch_radius`` (:attr:`capsule_radii`). Roll and pitch
    are taken as exactly zero: a servo that holds them within ``eps`` rad moves the wrist
    points by up to ``eps`` times their distance from the tip (about 10 um per mrad for the
    PSM's wrist-yaw point), which a filter's margin must cover.

    Args:
        rcm: ``(3,)`` the remote centre of motion, metres.
        yaw_offset: ``(3,)`` wrist-yaw point minus tip.
        pitch_offset: ``(3,)`` base of the wrist-pitch point's model, relative to the tip.
        pitch_lever: length of the wrist link (pitch to yaw point), metres.
        pitch_pivot: ``(3,)`` the point the wrist leans towards.
        pitch_radius: bound on the model's error for the wrist-pitch point, metres.
        radii: ``(3,)`` the instrument's own radius over shaft, wrist and jaws, metres.
    """

    rcm: np.ndarray
    yaw_offset: np.ndarray
    pitch_offset: np.ndarray
    pitch_lever: float
    pitch_pivot: np.ndarray
    pitch_radius: float
    radii: np.ndarray

    def __post_init__(self) -> None:
        for name in ("rcm", "yaw_offset", "pitch_offset", "pitch_pivot"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 3 finite numbers (metres), got {v!r}")
            object.__setattr__(self, name, v)
        radii = np.asarray(self.radii, dtype=np.float64)
        if radii.shape != (3,) or not np.all(np.isfinite(radii)) or np.any(radii < 0):
            raise ValueError(f"radii must be 3 finite non-negative numbers (shaft, wrist, jaws), "
                             f"got {self.radii!r}")
        object.__setattr__(self, "radii", radii)
        for name in ("pitch_lever", "pitch_radius"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite non-negative number, got {v!r}")
            object.__setattr__(self, name, v)

    @classmethod
    def from_geometry(cls, rcm: Any, geometry: dict[str, Any], radii: Any,
                      pitch_point: int = 0, yaw_point: int = 1) -> RCMInstrument:
        """The instrument of an env's published geometry: ``geometry`` as
        ``tool_point_geometry()`` returns it (``base``, ``lever``, ``radius``, ``pivot``), the
        indices of the wrist-pitch and wrist-yaw points in it, the arm's ``rcm`` and the
        capsule ``radii`` (shaft, wrist, jaws)."""
        base = np.asarray(geometry["base"], dtype=np.float64)
        lever = np.asarray(geometry["lever"], dtype=np.float64)
        radius = np.asarray(geometry["radius"], dtype=np.float64)
        if lever[yaw_point] != 0.0 or radius[yaw_point] != 0.0:
            raise ValueError("the wrist-yaw point must be a fixed offset from the tip (lever 0, "
                             f"radius 0), got lever {lever[yaw_point]}, radius "
                             f"{radius[yaw_point]}")
        return cls(rcm=rcm, yaw_offset=base[yaw_point], pitch_offset=base[pitch_point],
                   pitch_lever=float(lever[pitch_point]), pitch_pivot=geometry["pivot"],
                   pitch_radius=float(radius[pitch_point]), radii=radii)

    @property
    def capsule_radii(self) -> np.ndarray:
        """``(3,)`` radii of the shaft, wrist and jaw capsules, the first two grown by
        ``pitch_radius``."""
        return self.radii + np.array([self.pitch_radius, self.pitch_radius, 0.0])

    def _lean(self, tip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = self.pitch_pivot - tip
        norm = np.linalg.norm(v, axis=-1, keepdims=True)
        if np.any(norm <= LENGTH_TOL):
            raise ValueError("the tip is at the wrist's pivot: the wrist direction is undefined")
        return v / norm, norm

    def chain(self, tip: Any) -> np.ndarray:
        """``(..., 4, 3)`` the chain ``[rcm, wrist-pitch point, wrist-yaw point, tip]``."""
        tip = np.asarray(tip, dtype=np.float64)
        unit, _ = self._lean(tip)
        pitch = tip + self.pitch_offset + 0.5 * self.pitch_lever * (np.array([0.0, 0.0, 1.0])
                                                                     + unit)
        rcm = np.broadcast_to(self.rcm, tip.shape)
        return np.stack((rcm, pitch, tip + self.yaw_offset, tip), axis=-2)

    def chain_jacobian(self, tip: Any) -> np.ndarray:
        """``(..., 4, 3, 3)`` ``dP_k / dtip`` of the chain points: zero for the fixed RCM,
        ``I - (lever / 2) (I - u u^T) / |v|`` for the pitch point (``u = v / |v|``), the
        identity for the wrist-yaw point and the tip."""
        tip = np.asarray(tip, dtype=np.float64)
        unit, norm = self._lean(tip)
        eye = np.broadcast_to(np.eye(3), (*tip.shape[:-1], 3, 3))
        proj = eye - unit[..., :, None] * unit[..., None, :]
        pitch = eye - 0.5 * self.pitch_lever * proj / norm[..., None]
        return np.stack((np.zeros_like(eye), pitch, eye, eye), axis=-3)


class InstrumentMargins(NamedTuple):
    """Margins of the capsule pairs of two instruments and their gradients with respect to
    the two tips.

    Attributes:
        values: ``(..., 3, 3)`` ``h_ij`` in metres (segment ``i`` of a, ``j`` of b; ``+inf``
            for exempt pairs).
        grad_a: ``(..., 3, 3, 3)`` ``dh_ij / dtip_a``.
        grad_b: ``(..., 3, 3, 3)`` ``dh_ij / dtip_b``.
    """

    values: np.ndarray
    grad_a: np.ndarray
    grad_b: np.ndarray


def instrument_margins(a: Any, tip_a: Any, b: Any, tip_b: Any,
                       clearance: float = 0.0, exempt: Any = None) -> InstrumentMargins:
    """Margins of every capsule pair of instruments ``a`` and ``b`` with tips ``tip_a`` and
    ``tip_b`` (``(..., 3)``), and their gradients with respect to both tips (the chain rule
    through :meth:`RCMInstrument.chain_jacobian`; any instrument with ``chain``,
    ``chain_jacobian`` and ``capsule_radii`` will do, e.g.
    :class:`ssp_gym.safety.instruments.PSMInstrument`). ``clearance`` and ``exempt`` as in
    :func:`capsule_margins`."""
    tip_a = np.asarray(tip_a, dtype=np.float64)
    tip_b = np.asarray(tip_b, dtype=np.float64)
    caps = capsule_margins(a.chain(tip_a), a.capsule_radii, b.chain(tip_b), b.capsule_radii,
                           clearance, exempt)
    grad_a = np.einsum("...ijkc,...kcd->...ijd", caps.grad_a, a.chain_jacobian(tip_a))
    grad_b = np.einsum("...ijkc,...kcd->...ijd", caps.grad_b, b.chain_jacobian(tip_b))
    return InstrumentMargins(caps.values, grad_a, grad_b)
