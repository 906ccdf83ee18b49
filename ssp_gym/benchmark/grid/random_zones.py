"""No-go zones sampled per episode on and near the expert's route (the ``random-zones`` profile).

The paper evaluates one zone per task, placed where it blocks the straight route to the first
target. To test whether the safety layer generalises, a cell with ``zone = "random"`` gives every
episode its own 1 to 3 zones (spheres and cylinders, radius 3 to 15 mm by default) on and near the
route the CLF follower and the scripted expert take: the polyline from the tool's start through
``env.unwrapped.reference_path()``.

How a zone is drawn (:func:`draw_route_zones`): a segment of the route with probability
proportional to its length, a point on it away from its ends (:data:`SEGMENT_SPAN`), a radius,
and a lateral offset perpendicular to the segment of up to ``offset`` radii (below one radius the
route passes through the zone; above it the zone sits beside the route). A cylinder's axis is
perpendicular to its segment at a random angle about it, its length a random multiple of its
radius.

How zones are validated (:func:`episode_zones`): exactly as the env validates ``nogo=``. The
zones are given to the env (``set_nogo``) and the episode is reset with the same seed; the env
resamples its episode when a zone comes too close to the start, an object, a goal or the tool
at a pose the task needs. If the zoned reset is the zone-free episode (same start, goal and
route), the zones are valid for it; otherwise the last zone is drawn again. Everything is drawn
from a generator seeded by the episode's reset seed, so the zones vary per episode, are the same
for every policy, bare and filtered, and are reproduced by the seed alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.validation import closest

__all__ = ["MAX_DRAWS", "SEGMENT_SPAN", "ZONE_SEED", "RandomZones", "draw_route_zones",
           "draw_zone", "episode_zones", "route_of"]

#: Fraction of a segment's ends where no zone centre is put (the ends are the start and the
#: waypoints, which the env keeps clear of zones anyway).
SEGMENT_SPAN = (0.15, 0.85)
#: Zone sets drawn per episode before giving up (each invalid one costs a reset).
MAX_DRAWS = 200
#: First word of the zone generator's seed (``(ZONE_SEED, reset_seed)``): the zones do not
#: reuse the env's own random stream.
ZONE_SEED = 0x5A0E
#: Segments shorter than this (metres) carry no zone (a via point held in place).
MIN_SEGMENT = 1e-3


@dataclass(frozen=True)
class RandomZones:
    """How the zones of one episode are drawn (the ``[random_zones]`` table of a profile).

    Args:
        count: ``[low, high]``: the number of zones, uniform over ``low..high``.
        radius: ``[low, high]`` metres, uniform.
        shapes: the shapes drawn from, with equal probability.
        offset: largest lateral offset of a zone centre from the route, in radii.
        length: ``[low, high]``: a cylinder's length in radii, uniform.
    """

    count: tuple[int, int] = (1, 3)
    radius: tuple[float, float] = (0.003, 0.015)
    shapes: tuple[str, ...] = ("sphere", "cylinder")
    offset: float = 1.5
    length: tuple[float, float] = (2.0, 6.0)

    def __post_init__(self) -> None:
        count = _pair(self.count, "count", int)
        if count[0] < 1 or count[1] < count[0]:
            raise ValueError(f"count must be [low, high] with 1 <= low <= high, got {self.count}")
        radius = _pair(self.radius, "radius", float)
        if not (0 < radius[0] <= radius[1] < math.inf):
            raise ValueError(f"radius must be [low, high] metres with 0 < low <= high, got "
                             f"{self.radius}")
        length = _pair(self.length, "length", float)
        if not (0 < length[0] <= length[1] < math.inf):
            raise ValueError(f"length must be [low, high] radii with 0 < low <= high, got "
                             f"{self.length}")
        if isinstance(self.shapes, str) or not self.shapes or any(
                s not in ("sphere", "cylinder") for s in self.shapes):
            raise ValueError(f"shapes must be a non-empty list of 'sphere' / 'cylinder', got "
                             f"{self.shapes!r}")
        if not (isinstance(self.offset, (int, float)) and not isinstance(self.offset, bool)
                and 0 <= self.offset < math.inf):
            raise ValueError(f"offset must be a number of radii >= 0, got {self.offset!r}")
        object.__setattr__(self, "count", count)
        object.__setattr__(self, "radius", radius)
        object.__setattr__(self, "length", length)
        object.__setattr__(self, "shapes", tuple(self.shapes))
        object.__setattr__(self, "offset", float(self.offset))

    @classmethod
    def from_dict(cls, table: Mapping[str, Any]) -> RandomZones:
        """From a ``[random_zones]`` table; unknown keys raise ``ValueError``."""
        unknown = sorted(set(table) - set(cls.__dataclass_fields__))
        if unknown:
            near = closest(unknown[0], cls.__dataclass_fields__)
            hint = f" (did you mean {near!r}?)" if near else ""
            raise ValueError(f"unknown keys {unknown}{hint}; allowed: "
                             f"{sorted(cls.__dataclass_fields__)}")
        return cls(**table)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able (lists for the pairs): what a cell carries to its worker."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _pair(value: Any, name: str, kind: type) -> tuple[Any, Any]:
    ok = (isinstance(value, (list, tuple)) and len(value) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
          and (kind is float or all(float(v).is_integer() for v in value)))
    if not ok:
        raise ValueError(f"{name} must be a pair [low, high] of {kind.__name__}s, got {value!r}")
    return kind(value[0]), kind(value[1])


def route_of(env: gym.Env, start: np.ndarray) -> np.ndarray:
    """The route ``(K, 3)``: ``start`` (the tool tip) then the env's reference waypoints."""
    waypoints = np.asarray(env.unwrapped.reference_path(), dtype=np.float64).reshape(-1, 3)
    return np.vstack([np.asarray(start, dtype=np.float64)[:3], waypoints])


def _perpendicular(direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A unit vector perpendicular to the unit ``direction``, at a uniform angle about it."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(direction, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(direction, e1)
    angle = rng.uniform(0.0, 2.0 * math.pi)
    return math.cos(angle) * e1 + math.sin(angle) * e2


def _segments(route: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    route = np.asarray(route, dtype=np.float64)
    seg = np.diff(route, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    weights = np.where(lengths >= MIN_SEGMENT, lengths, 0.0)
    if not weights.any():
        raise ValueError(f"the route {route.round(4).tolist()} has no segment of "
                         f"{MIN_SEGMENT * 1e3:g} mm or more to put a zone on")
    return route, seg, weights / weights.sum()


def draw_zone(route: np.ndarray, spec: RandomZones, rng: np.random.Generator) -> dict[str, Any]:
    """One zone on or near ``route`` (a ``nogo=`` dict; see the module docstring).

    Raises:
        ValueError: the route has no segment of at least :data:`MIN_SEGMENT`.
    """
    route, seg, p = _segments(route)
    i = int(rng.choice(len(seg), p=p))
    direction = seg[i] / np.linalg.norm(seg[i])
    on_route = route[i] + rng.uniform(*SEGMENT_SPAN) * seg[i]
    radius = float(rng.uniform(*spec.radius))
    shape = spec.shapes[int(rng.integers(len(spec.shapes)))]
    center = on_route + rng.uniform(0.0, spec.offset) * radius * _perpendicular(direction, rng)
    if shape == "sphere":
        return {"type": "sphere", "center": center.tolist(), "radius": radius}
    return {"type": "cylinder", "center": center.tolist(),
            "axis": _perpendicular(direction, rng).tolist(), "radius": radius,
            "length": float(rng.uniform(*spec.length)) * radius}


def draw_route_zones(route: np.ndarray, spec: RandomZones,
                     rng: np.random.Generator) -> list[dict[str, Any]]:
    """A set of ``spec.count`` zones on and near ``route`` (not validated)."""
    n = int(rng.integers(spec.count[0], spec.count[1] + 1))
    return [draw_zone(route, spec, rng) for _ in range(n)]


def _episode_signature(env: gym.Env, obs: dict[str, Any]) -> np.ndarray:
    """What identifies an episode: its goal, the tool's start pose and the route."""
    return np.concatenate([np.asarray(obs["desired_goal"], dtype=np.float64).ravel(),
                           np.asarray(obs["observation"], dtype=np.float64)[:7],
                           np.asarray(env.unwrapped.reference_path(), dtype=np.float64).ravel()])


def episode_zones(env: gym.Env, reset_seed: int, spec: RandomZones,
                  max_draws: int = MAX_DRAWS) -> list[dict[str, Any]]:
    """Zones for the episode of ``reset_seed``, valid as ``nogo=`` for it, and leave them set.

    The number of zones is drawn first (uniform over ``spec.count``); then each zone is drawn
    until the set so far is valid (so the count keeps its distribution; a zone that comes too
    close to what the env protects is replaced, which makes small zones and zones beside the
    route somewhat more frequent than drawn). ``env`` is any env over an SSP env (its
    ``unwrapped`` is reset here, zone-free, then with each candidate set); after the call
    ``env.unwrapped`` has the zones, so the caller's ``env.reset(seed=reset_seed)`` (through its
    wrappers) starts the zone-free episode with these zones.

    Raises:
        ValueError: a zone found no valid place in ``max_draws`` draws (shrink ``radius``).
    """
    base = env.unwrapped
    rng = np.random.default_rng((ZONE_SEED, int(reset_seed)))
    base.set_nogo(None)
    obs, _ = base.reset(seed=int(reset_seed))
    free = _episode_signature(env, obs)
    route = route_of(env, obs["observation"][:3])
    zones: list[dict[str, Any]] = []
    for _ in range(int(rng.integers(spec.count[0], spec.count[1] + 1))):
        for _ in range(max_draws):
            candidate = zones + [draw_zone(route, spec, rng)]
            if _valid(env, reset_seed, candidate, free):
                zones = candidate
                break
        else:
            base.set_nogo(None)
            raise ValueError(
                f"no valid place for random zone {len(zones) + 1} of reset seed {reset_seed} "
                f"in {max_draws} draws ({spec}): every draw came too close to the start, an "
                "object, a goal or a tool pose the task needs; shrink radius or count")
    base.set_nogo(zones)
    return zones


def _valid(env: gym.Env, reset_seed: int, zones: list[dict[str, Any]],
           free: np.ndarray) -> bool:
    """Whether the env accepts ``zones`` for the zone-free episode ``free`` of ``reset_seed``:
    its reset with them keeps that episode (it resamples one when a zone is too close)."""
    base = env.unwrapped
    base.set_nogo(zones)
    try:
        obs, _ = base.reset(seed=int(reset_seed))
    except ValueError:  # no episode of the env's generator keeps clear of these zones
        return False
    sig = _episode_signature(env, obs)
    return sig.shape == free.shape and bool(np.array_equal(sig, free))
