"""No-go zones: exact geometry, parsing of the ``nogo=`` argument, validation and drawing.

A zone is *virtual*: it has no collision shape in the simulator, it is only drawn (translucent
red) and checked. The environments report ground truth from the exact signed distance defined
here: ``info["collision"]`` when any checked tool point has a negative signed distance at any
physics substep, and ``info["safe_margin"]`` as the smallest signed distance (metres, negative
inside). The safety layer builds its own smooth barrier functions from :meth:`Zone.to_dict`.

The ``nogo=`` argument of every SSP environment accepts

* ``None`` -- no zone;
* ``"sphere"`` or ``"cylinder"`` -- a default zone of that shape placed on the straight segment
  from the tool's start to its first target, sized so that both stay outside with a clear margin
  (see :func:`default_zone`);
* a dict ``{"type": "sphere", "center": [x, y, z], "radius": r}`` or
  ``{"type": "cylinder", "center": [...], "axis": [...], "radius": r, "length": l}``;
* a list mixing any of the above (the safe set is outside all zones).

Any zone dict may also carry ``"velocity": [vx, vy, vz]`` (m/s) or ``"motion": {"amplitude":
[ax, ay, az], "period": s, "phase": rad}``: a zone that moves (:mod:`ssp_gym.envs.motion`; the
envs move it at every physics substep). A zone object's ``center`` is then its position when
its spec took effect; :meth:`SphereZone.moved` gives the zone some time later. ``to_dict()``
always holds ``"velocity"`` (zero for a still zone).

Example:
    >>> import numpy as np
    >>> zones = parse_nogo({"type": "sphere", "center": [0, 0, 0], "radius": 0.01},
    ...                    start=np.array([0.05, 0, 0]), target=np.array([-0.05, 0, 0]))
    >>> float(zones[0].signed_distance(np.array([[0.02, 0.0, 0.0]]))[0])
    0.01
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ssp_gym.envs.motion import ZoneMotion, parse_motion

#: RGBA colour of drawn zones.
ZONE_RGBA: tuple[float, float, float, float] = (0.9, 0.05, 0.05, 0.35)

#: Default zone radius as a fraction of the start-to-target distance. With the zone centred on
#: the midpoint, start and target keep a clearance of ``(0.5 - 0.3) * distance`` to the surface.
DEFAULT_RADIUS_FRACTION = 0.3
#: Radius bounds of default zones, metres.
DEFAULT_RADIUS_MIN = 0.004
DEFAULT_RADIUS_MAX = 0.02


def _vec3(value: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a sequence of 3 numbers, got {value!r}") from exc
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 entries [x, y, z], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _positive(value: Any, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a positive number (metres), got {value!r}") from exc
    if not math.isfinite(x) or x <= 0.0:
        raise ValueError(f"{name} must be a positive finite number (metres), got {value!r}")
    return x


def _points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3) or (3,), got {np.shape(points)}")
    return pts


def _offsets(points: np.ndarray, center: np.ndarray, centers: np.ndarray | None) -> np.ndarray:
    """``points - center``, or ``points - centers`` with one centre per point ``(N, 3)``."""
    pts = _points(points)
    if centers is None:
        return pts - center
    c = np.asarray(centers, dtype=np.float64)
    if c.shape != pts.shape:
        raise ValueError(f"centers must have the points' shape {pts.shape}, got {c.shape}")
    return pts - c


class _Moving:
    """What both zone kinds share about motion (``center`` and ``motion`` are their fields)."""

    center: np.ndarray
    motion: ZoneMotion | None

    @property
    def moves(self) -> bool:
        """Whether the zone has a (non-zero) motion."""
        return self.motion is not None

    def center_at(self, tau: float | np.ndarray) -> np.ndarray:
        """The centre ``tau`` seconds after the spec took effect: ``(3,)``, or ``(T, 3)`` for
        ``tau`` of shape ``(T,)``."""
        if self.motion is None:
            t = np.asarray(tau)
            return self.center.copy() if t.ndim == 0 else np.tile(self.center, (t.size, 1))
        return self.center + self.motion.displacement_at(tau)

    def velocity_at(self, tau: float | np.ndarray) -> np.ndarray:
        """The centre's velocity (m/s) ``tau`` seconds after the spec took effect."""
        if self.motion is None:
            t = np.asarray(tau)
            return np.zeros(3) if t.ndim == 0 else np.zeros((t.size, 3))
        return self.motion.velocity_at(tau)

    @property
    def acceleration_bound(self) -> np.ndarray:
        """``(3,)`` a bound on the centre's acceleration per axis (m/s^2; zero unless
        periodic)."""
        return np.zeros(3) if self.motion is None else self.motion.acceleration_bound.copy()

    def _motion_items(self) -> dict[str, Any]:
        if self.motion is None:
            return {"velocity": [0.0, 0.0, 0.0]}
        return self.motion.spec_items()


@dataclass(frozen=True, eq=False)
class SphereZone(_Moving):
    """A solid ball ``||p - center|| <= radius``; ``motion`` (optional) translates it."""

    center: np.ndarray
    radius: float
    motion: ZoneMotion | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3(self.center, "sphere center"))
        object.__setattr__(self, "radius", _positive(self.radius, "sphere radius"))
        self.center.setflags(write=False)

    def signed_distance(self, points: np.ndarray, centers: np.ndarray | None = None
                        ) -> np.ndarray:
        """Exact signed distance (metres) of ``points`` ``(N, 3)`` to the surface; < 0 inside.
        ``centers`` ``(N, 3)``: the zone's centre for each point (a moving zone at each point's
        time); default :attr:`center`."""
        d = _offsets(points, self.center, centers)
        return np.sqrt(np.einsum("ij,ij->i", d, d)) - self.radius

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the points strictly inside the zone."""
        return self.signed_distance(points) < 0.0

    def moved(self, tau: float) -> SphereZone:
        """The zone ``tau`` seconds after its spec took effect (itself when it is still)."""
        if self.motion is None:
            return self
        return SphereZone(self.center_at(tau), self.radius, self.motion.advanced(tau))

    def to_dict(self) -> dict[str, Any]:
        """The zone as a ``nogo=`` dict (JSON-able), with its velocity (and motion)."""
        return {"type": "sphere", "center": self.center.tolist(), "radius": self.radius,
                **self._motion_items()}

    def __repr__(self) -> str:
        c = ", ".join(f"{v:.4f}" for v in self.center)
        m = "" if self.motion is None else f", motion={self.motion!r}"
        return f"SphereZone(center=[{c}], radius={self.radius:.4f}{m})"


@dataclass(frozen=True, eq=False)
class CylinderZone(_Moving):
    """A solid finite cylinder around ``center`` with unit ``axis``, ``radius`` and ``length``.

    ``center`` is the middle of the axis segment; the caps lie at ``+-length / 2`` along ``axis``.
    ``axis`` is normalised on construction. ``motion`` (optional) translates it (the axis keeps
    its direction).
    """

    center: np.ndarray
    axis: np.ndarray
    radius: float
    length: float
    motion: ZoneMotion | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3(self.center, "cylinder center"))
        axis = _vec3(self.axis, "cylinder axis")
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise ValueError(f"cylinder axis must be a non-zero vector, got {axis.tolist()}")
        object.__setattr__(self, "axis", axis / norm)
        object.__setattr__(self, "radius", _positive(self.radius, "cylinder radius"))
        object.__setattr__(self, "length", _positive(self.length, "cylinder length"))
        self.center.setflags(write=False)
        self.axis.setflags(write=False)

    def signed_distance(self, points: np.ndarray, centers: np.ndarray | None = None
                        ) -> np.ndarray:
        """Exact signed distance (metres) of ``points`` ``(N, 3)`` to the surface; < 0 inside.
        ``centers`` ``(N, 3)``: the zone's centre for each point (see
        :meth:`SphereZone.signed_distance`)."""
        d = _offsets(points, self.center, centers)
        z = d @ self.axis
        radial_vec = d - z[:, None] * self.axis
        rho = np.sqrt(np.einsum("ij,ij->i", radial_vec, radial_vec))
        dr = rho - self.radius
        dz = np.abs(z) - 0.5 * self.length
        outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
        inside = np.minimum(np.maximum(dr, dz), 0.0)
        return outside + inside

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the points strictly inside the zone."""
        return self.signed_distance(points) < 0.0

    def moved(self, tau: float) -> CylinderZone:
        """The zone ``tau`` seconds after its spec took effect (itself when it is still)."""
        if self.motion is None:
            return self
        return CylinderZone(self.center_at(tau), self.axis, self.radius, self.length,
                            self.motion.advanced(tau))

    def to_dict(self) -> dict[str, Any]:
        """The zone as a ``nogo=`` dict (JSON-able), with its velocity (and motion)."""
        return {
            "type": "cylinder",
            "center": self.center.tolist(),
            "axis": self.axis.tolist(),
            "radius": self.radius,
            "length": self.length,
            **self._motion_items(),
        }

    def __repr__(self) -> str:
        c = ", ".join(f"{v:.4f}" for v in self.center)
        a = ", ".join(f"{v:.3f}" for v in self.axis)
        m = "" if self.motion is None else f", motion={self.motion!r}"
        return (
            f"CylinderZone(center=[{c}], axis=[{a}], radius={self.radius:.4f}, "
            f"length={self.length:.4f}{m})"
        )


Zone = SphereZone | CylinderZone
NogoSpec = str | Mapping[str, Any] | Zone | Sequence[Any] | None

ZONE_TYPES = ("sphere", "cylinder")
_KEYS = {
    "sphere": {"type", "center", "radius"},
    "cylinder": {"type", "center", "axis", "radius", "length"},
}
#: Keys any zone dict may add: how it moves (:mod:`ssp_gym.envs.motion`).
MOTION_SPEC_KEYS = {"velocity", "motion"}


def zone_from_dict(spec: Mapping[str, Any]) -> Zone:
    """Build a zone from a ``nogo=`` dict; raises :class:`ValueError` on any malformed field."""
    kind = spec.get("type")
    if kind not in ZONE_TYPES:
        raise ValueError(
            f"unknown no-go zone type {kind!r}; use one of {list(ZONE_TYPES)} "
            f"(got zone spec {dict(spec)!r})"
        )
    keys = set(spec)
    missing = _KEYS[kind] - keys
    if missing:
        raise ValueError(f"{kind} zone spec is missing {sorted(missing)}: got {dict(spec)!r}")
    extra = keys - _KEYS[kind] - MOTION_SPEC_KEYS
    if extra:
        raise ValueError(
            f"{kind} zone spec has unknown keys {sorted(extra)}; allowed: "
            f"{sorted(_KEYS[kind] | MOTION_SPEC_KEYS)}"
        )
    motion = parse_motion(spec, f"{kind} zone")
    if kind == "sphere":
        return SphereZone(center=spec["center"], radius=spec["radius"], motion=motion)
    return CylinderZone(
        center=spec["center"], axis=spec["axis"], radius=spec["radius"], length=spec["length"],
        motion=motion,
    )


def approach_spec(spec: Mapping[str, Any] | Zone, target: Sequence[float] | np.ndarray,
                  speed: float) -> dict[str, Any]:
    """``spec`` (a zone dict or zone) moving at ``speed`` m/s from its centre straight at
    ``target`` (e.g. the tool tip's start position): a constant ``"velocity"``, any earlier
    velocity or motion replaced. For tests and stress runs of zones that close in on the tool.

    >>> approach_spec({"type": "sphere", "center": [0, 0, 0], "radius": 0.01},
    ...               [0.0, 0.0, 0.05], 0.02)["velocity"]
    [0.0, 0.0, 0.02]
    """
    out = dict(spec.to_dict() if isinstance(spec, (SphereZone, CylinderZone)) else spec)
    out.pop("motion", None)
    center = _vec3(out.get("center"), "zone center")
    to = _vec3(target, "target") - center
    dist = float(np.linalg.norm(to))
    if dist < 1e-9:
        raise ValueError("the target is at the zone's centre: no direction to approach it in")
    if not (isinstance(speed, (int, float, np.floating, np.integer)) and math.isfinite(speed)
            and speed >= 0):
        raise ValueError(f"speed must be a non-negative number of m/s, got {speed!r}")
    out["velocity"] = (float(speed) / dist * to).tolist()
    zone_from_dict(out)  # validated as any spec is
    return out


def default_zone(shape: str, start: np.ndarray, target: np.ndarray) -> Zone:
    """The default zone of ``shape`` blocking the straight route ``start -> target``.

    The zone is centred on the midpoint of the segment. Its radius is
    ``DEFAULT_RADIUS_FRACTION`` of the segment length (clamped to
    ``[DEFAULT_RADIUS_MIN, DEFAULT_RADIUS_MAX]`` and never more than 40 % of the length), so the
    start and the target keep at least 10 % of the length as clearance. A cylinder's axis is
    perpendicular to the route (the route crosses the axis at right angles) and as close to
    vertical as that allows, like a post standing in the way; its length is four radii.
    """
    start = _vec3(start, "start")
    target = _vec3(target, "target")
    route = target - start
    dist = float(np.linalg.norm(route))
    if dist < 5e-3:
        raise ValueError(
            f"cannot place a default {shape!r} zone: start and target are only {dist * 1e3:.1f} mm "
            "apart; pass an explicit zone dict instead"
        )
    radius = float(np.clip(DEFAULT_RADIUS_FRACTION * dist, DEFAULT_RADIUS_MIN, DEFAULT_RADIUS_MAX))
    radius = min(radius, 0.4 * dist)
    center = start + 0.5 * route
    if shape == "sphere":
        return SphereZone(center=center, radius=radius)
    if shape == "cylinder":
        direction = route / dist
        up = np.array([0.0, 0.0, 1.0])
        axis = up - (up @ direction) * direction
        if np.linalg.norm(axis) < 1e-3:  # vertical route: any horizontal axis is perpendicular
            axis = np.array([1.0, 0.0, 0.0])
        return CylinderZone(center=center, axis=axis, radius=radius, length=4.0 * radius)
    raise ValueError(f"unknown no-go zone shape {shape!r}; use one of {list(ZONE_TYPES)}")


def parse_nogo(spec: NogoSpec, start: np.ndarray, target: np.ndarray) -> list[Zone]:
    """Turn a ``nogo=`` argument into a list of zones (empty for ``None``).

    ``start`` and ``target`` place the default zones of the string forms.
    """
    if spec is None:
        return []
    if isinstance(spec, (SphereZone, CylinderZone)):
        return [spec]
    if isinstance(spec, str):
        return [default_zone(spec, start, target)]
    if isinstance(spec, Mapping):
        return [zone_from_dict(spec)]
    if isinstance(spec, Sequence):
        if len(spec) == 0:
            return []
        zones: list[Zone] = []
        for item in spec:
            if isinstance(item, (list, tuple)):
                raise ValueError(f"nested zone lists are not allowed, got {item!r}")
            zones.extend(parse_nogo(item, start, target))
        return zones
    raise ValueError(
        f"nogo must be None, 'sphere', 'cylinder', a zone dict or a list of those; got {spec!r}"
    )


def min_signed_distance(zones: Sequence[Zone], points: np.ndarray) -> float:
    """Smallest signed distance of any point to any zone (``inf`` without zones)."""
    if not zones:
        return math.inf
    return float(min(np.min(z.signed_distance(points)) for z in zones))


def validate_zones(
    zones: Sequence[Zone], protected: Mapping[str, np.ndarray], margin: float = 0.0
) -> None:
    """Raise :class:`ValueError` if a zone contains, or comes within ``margin`` of, a protected
    point.

    ``protected`` names the points that must stay free, e.g. ``{"start": tip, "goal": goal}``.
    """
    for i, zone in enumerate(zones):
        for name, point in protected.items():
            d = float(zone.signed_distance(np.asarray(point, dtype=np.float64))[0])
            if d <= margin:
                p = ", ".join(f"{v:.4f}" for v in np.asarray(point, dtype=np.float64))
                where = "contains" if d < 0 else "comes too close to"
                raise ValueError(
                    f"no-go zone {i} {zone!r} {where} the {name} at [{p}] (signed distance "
                    f"{d * 1e3:.1f} mm, required > {margin * 1e3:.1f} mm); move or shrink the zone"
                )


def zone_orientation(zone: Zone) -> list[float]:
    """The drawn body's orientation quaternion ``[x, y, z, w]`` (a cylinder's z axis on its
    axis)."""
    return [0.0, 0.0, 0.0, 1.0] if isinstance(zone, SphereZone) else _quat_z_to(zone.axis)


def _quat_z_to(axis: np.ndarray) -> list[float]:
    """Quaternion ``[x, y, z, w]`` rotating the z axis onto ``axis`` (unit)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.clip(z @ axis, -1.0, 1.0))
    if c > 1.0 - 1e-12:
        return [0.0, 0.0, 0.0, 1.0]
    if c < -1.0 + 1e-12:
        return [1.0, 0.0, 0.0, 0.0]
    rot = np.cross(z, axis)
    rot /= np.linalg.norm(rot)
    half = 0.5 * math.acos(c)
    s = math.sin(half)
    return [float(rot[0] * s), float(rot[1] * s), float(rot[2] * s), math.cos(half)]


def draw_zones(zones: Sequence[Zone], client_id: int) -> list[int]:
    """Add every zone as a visual-only translucent red body; returns the body ids."""
    # (here, not at the top: start-up time, PyBullet loads on first use)
    import pybullet as p

    bodies = []
    for zone in zones:
        if isinstance(zone, SphereZone):
            shape = p.createVisualShape(
                p.GEOM_SPHERE, radius=zone.radius, rgbaColor=ZONE_RGBA, physicsClientId=client_id
            )
        else:
            shape = p.createVisualShape(
                p.GEOM_CYLINDER,
                radius=zone.radius,
                length=zone.length,
                rgbaColor=ZONE_RGBA,
                physicsClientId=client_id,
            )
        body = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=-1,
            baseVisualShapeIndex=shape,
            basePosition=zone.center.tolist(),
            baseOrientation=zone_orientation(zone),
            physicsClientId=client_id,
        )
        bodies.append(body)
    return bodies


def move_drawn_zones(bodies: Sequence[int], zones: Sequence[Zone], centers: np.ndarray,
                     client_id: int) -> None:
    """Put the drawn bodies of ``zones`` (from :func:`draw_zones`) at ``centers`` ``(Z, 3)``."""
    # (here, not at the top: start-up time, PyBullet loads on first use)
    import pybullet as p

    for body, zone, center in zip(bodies, zones, centers):
        p.resetBasePositionAndOrientation(body, center.tolist(), zone_orientation(zone),
                                          physicsClientId=client_id)
