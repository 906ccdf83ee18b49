"""From the environment's exact no-go zones to the safety filter's barrier functions.

The environment counts a collision when any of its checked tool points (the distal tool segment,
see :mod:`ssp_gym.envs.psm_env`) enters a zone. The filter's state is the tool-tip pose, so each
checked point ``p_k = tip + o_k`` gets its own barrier on the tip position: the zone shifted by
``-o_k`` (:func:`zone_barriers`). That is exact for points at fixed offsets from the tip. Points
that the yaw turns by a horizontal part of at most ``rho_k`` get the zone also grown by ``rho_k``
(a sphere's radius, a cylinder's radius and half-length), which contains every yaw. The points
above the PSM's wrist also turn with the shaft's tilt; :mod:`ssp_gym.wrappers.tool_points` maps
them exactly. A further ``margin`` (metres) inflates every zone as a guard band.

Besides the zones, a PSM env clips what it is commanded: the position target to its workspace box
(:func:`workspace_barriers`, six walls) and the yaw target to ``+-yaw_limit``
(:class:`~ssp_gym.safety.protocols.YawLimitedEnv`). A clipped step moves the tool less than the
model predicts (a saturation a control-affine model cannot represent), so a filter must not lead
a policy onto a clip: outside the clip-free set the model's error bounds do not hold.
:func:`yaw_barriers` keeps the yaw one full yaw step inside the limit, so *no* action can press
on the yaw clip, whatever the servo lag; :func:`domain_barriers` makes those rows for a model
whose state holds the pose's yaw (a position-only model predicts no yaw and gets none).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ssp_gym.envs.zones import CylinderZone, SphereZone, Zone, zone_from_dict
from ssp_gym.safety import Barrier, Cylinder, HalfSpace, Sphere, YawLimitedEnv

__all__ = ["YAW_OBSERVATION_INDEX", "as_zones", "domain_barriers",
           "workspace_barriers", "yaw_barriers", "zone_barriers", "HalfSpace"]

#: Where the tool's yaw sits in an SSP observation (the pose ``[x, y, z, roll, pitch, yaw]``
#: first, :class:`~ssp_gym.safety.protocols.SafetyEnv`).
YAW_OBSERVATION_INDEX = 5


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


def yaw_barriers(yaw_limit: float, max_yaw_step: float, yaw_index: int) -> list[Barrier]:
    """Two :class:`~ssp_gym.safety.HalfSpace` rows on state entry ``yaw_index`` keeping
    ``|yaw| <= yaw_limit - max_yaw_step`` (rad).

    An env that sets the yaw target to ``yaw + max_yaw_step * dyaw`` (``|dyaw| <= 1``) and clips
    it to ``+-yaw_limit`` never clips a target commanded from inside this band, whatever the
    action and the servo lag: the margin of one full step makes the band the clip-free set of
    every action, not only of the filtered one. (A margin sized by the lag alone, ``(1 - k)``
    steps with ``k`` the share of a target step the servo covers in one period, would hold only
    for a model that predicts ``k`` exactly.)

    Raises:
        ValueError: a limit or step that is not a positive number, a step of at least the
            limit (no yaw would keep every target inside the clip), or a negative index.
    """
    limit, step = float(yaw_limit), float(max_yaw_step)
    if not (math.isfinite(limit) and limit > 0 and math.isfinite(step) and step > 0):
        raise ValueError(f"yaw_limit and max_yaw_step must be positive numbers of radians, got "
                         f"{yaw_limit!r} and {max_yaw_step!r}")
    if step >= limit:
        raise ValueError(
            f"max_yaw_step {step:.4g} rad is not below yaw_limit {limit:.4g} rad: no yaw keeps "
            "every commanded target inside the yaw clip; make the env's max_yaw_step smaller")
    if isinstance(yaw_index, bool) or not isinstance(yaw_index, (int, np.integer)) \
            or yaw_index < 0:
        raise ValueError(f"yaw_index must be a state index >= 0, got {yaw_index!r}")
    band = limit - step
    return [HalfSpace([1.0], [-band], (int(yaw_index),)),
            HalfSpace([-1.0], [band], (int(yaw_index),))]


def domain_barriers(contract: Any, state_indices: Sequence[int] | None) -> list[Barrier]:
    """The rows that keep a filter inside its model's domain with respect to the env's yaw
    clip: :func:`yaw_barriers` when ``contract`` (an env's ``unwrapped``) is a
    :class:`~ssp_gym.safety.protocols.YawLimitedEnv` and the model's state holds the pose's yaw;
    else none.

    Args:
        contract: the env's public contract (``env.unwrapped``), or ``None``.
        state_indices: the observation entry of each model state entry (a
            :class:`~ssp_gym.dynamics.ControlAffineODE`'s ``state_indices``: ``(0, ..., 5)`` for
            the full pose, ``(0, 1, 2)`` for the position); ``None`` (a model that does not say
            what its state is): none.
    """
    if contract is None or state_indices is None or not isinstance(contract, YawLimitedEnv):
        return []
    layout = [int(i) for i in state_indices]
    if YAW_OBSERVATION_INDEX not in layout:
        return []
    return yaw_barriers(contract.yaw_limit, contract.max_yaw_step,
                        layout.index(YAW_OBSERVATION_INDEX))
