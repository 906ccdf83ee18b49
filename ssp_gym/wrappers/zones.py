"""From the environment's exact no-go zones to the safety filter's barrier functions.

The environment counts a collision when any of its checked tool points (the distal tool segment,
see :mod:`ssp_gym.envs.psm_env`) enters a zone. The filter's state is the tool-tip pose, so each
checked point ``p_k = tip + o_k`` gets its own barrier on the tip position: the zone shifted by
``-o_k`` (:func:`zone_barriers`). That is exact for points at fixed offsets from the tip. Points
that the yaw turns by a horizontal part of at most ``rho_k`` get the zone also grown by ``rho_k``
(a sphere's radius, a cylinder's radius and half-length), which contains every yaw. The points
above the PSM's wrist also turn with the shaft's tilt; :mod:`ssp_gym.wrappers.tool_points` maps
them exactly. A further ``margin`` (metres) inflates every zone as a guard band.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ssp_gym.envs.zones import CylinderZone, SphereZone, Zone, zone_from_dict
from ssp_gym.safety import Barrier, Cylinder, HalfSpace, Sphere

__all__ = ["as_zones", "spatial_barriers", "workspace_barriers", "zone_barriers", "HalfSpace"]


def zone_barriers(
    zones: Sequence[Zone],
    offsets: np.ndarray | None = None,
    margin: float = 0.0,
    state_indices: Sequence[int] = (0, 1, 2),
    radii: np.ndarray | None = None,
) -> list[Barrier]:
    """Barriers on the tip position keeping every checked tool point out of every zone.

    Args:
        zones: the env's zones (:class:`~ssp_gym.envs.zones.SphereZone` /
            :class:`~ssp_gym.envs.zones.CylinderZone`).
        offsets: ``(K, 3)`` tool points relative to the tip (default: the tip only); with
            ``radii``, the centres of balls holding them.
        margin: guard band in metres added to every zone.
        state_indices: where the tip position sits in the filter's state.
        radii: ``(K,)`` radii of those balls. Default: the offsets' horizontal parts, each
            offset's vertical part being the centre (offsets that only the yaw turns).

    Each barrier carries ``zone_index``, the position of its zone in ``zones``. A zone's
    ``velocity`` or ``motion`` does not enter the barriers (they are built where the zone is
    now): :mod:`ssp_gym.wrappers.moving_zones` gives the filter their time derivative.
    """
    if margin < 0 or not np.isfinite(margin):
        raise ValueError(f"margin must be a non-negative number of metres, got {margin}")
    off = np.zeros((1, 3)) if offsets is None else np.asarray(offsets, dtype=np.float64)
    if radii is None:
        shift = np.zeros_like(off)
        shift[:, 2] = off[:, 2]
        rho = np.hypot(off[:, 0], off[:, 1])
    else:
        shift, rho = off, np.asarray(radii, dtype=np.float64)
        if rho.shape != (off.shape[0],) or not np.all(rho >= 0):
            raise ValueError(f"radii must be {off.shape[0]} non-negative numbers, got {rho}")
    out: list[Barrier] = []
    for i, zone in enumerate(zones):
        for c, r in zip(shift, rho):
            grow = float(r) + margin
            center = zone.center - c
            bar: Barrier
            if isinstance(zone, SphereZone):
                bar = Sphere(center, zone.radius + grow, state_indices=state_indices)
            elif isinstance(zone, CylinderZone):
                bar = Cylinder(center, zone.axis, zone.radius + grow, zone.length + 2.0 * grow,
                               state_indices=state_indices)
            else:  # pragma: no cover - zones.py only makes the two kinds
                raise ValueError(f"unsupported zone {zone!r}")
            bar.zone_index = i  # which zone it keeps out of (moving_zones finds rows by it)
            out.append(bar)
    return out


def as_zones(zones: Sequence[Zone | Mapping[str, Any]]) -> list[Zone]:
    """Zones from zone objects or ``nogo=`` dicts (as an env's ``zone_specs()`` gives them),
    validated as ``nogo=`` is."""
    return [z if isinstance(z, (SphereZone, CylinderZone)) else zone_from_dict(z) for z in zones]


def workspace_barriers(
    low: Sequence[float] | np.ndarray, high: Sequence[float] | np.ndarray,
    state_indices: Sequence[int] = (0, 1, 2),
) -> list[Barrier]:
    """Six :class:`~ssp_gym.safety.HalfSpace` rows keeping the tip inside the box
    ``low <= x <= high`` (metres)."""
    lo = np.asarray(low, dtype=np.float64).reshape(-1)
    hi = np.asarray(high, dtype=np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
        raise ValueError(f"the workspace must be two (3,) corners with low < high, got {lo}, {hi}")
    out: list[Barrier] = []
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = 1.0
        out.append(HalfSpace(e, lo, state_indices))
        out.append(HalfSpace(-e, hi, state_indices))
    return out


def spatial_barriers(
    zones: Sequence[Zone | Mapping[str, Any]],
    *,
    geometry: Mapping[str, Any] | None = None,
    offsets: np.ndarray | None = None,
    workspace: tuple[np.ndarray, np.ndarray] | None = None,
    margin: float = 0.0,
    extra: Sequence[Barrier] = (),
    state_indices: Sequence[int] = (0, 1, 2),
) -> list[Barrier]:
    """Every spatial row of a filter: ``extra``, the zones for every checked tool point
    (:func:`~ssp_gym.wrappers.tool_points.tool_point_barriers` with the env's ``geometry``, or
    its ``offsets`` at the current pose, or the tip alone), then the workspace walls."""
    from ssp_gym.wrappers.tool_points import tool_point_barriers

    out = list(extra)
    if zones:
        out.extend(tool_point_barriers(as_zones(zones), geometry=geometry, offsets=offsets,
                                       margin=margin, state_indices=state_indices))
    if workspace is not None:
        out.extend(workspace_barriers(workspace[0], workspace[1], state_indices))
    return out
