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

from collections.abc import Sequence

import numpy as np

from ssp_gym.envs.zones import CylinderZone, SphereZone, Zone
from ssp_gym.safety import Barrier, Cylinder, Sphere
from ssp_gym.safety.barriers import StackedBarriers

__all__ = ["zone_barriers", "tool_point_offsets", "HalfSpace", "workspace_barriers"]


def tool_point_offsets(env: object) -> np.ndarray:
    """Offsets ``(K, 3)`` of the env's checked tool points from the tool tip.

    Uses ``env.unwrapped.tool_point_offsets()`` when the env has it; otherwise only the tip
    (a single zero offset).
    """
    base = getattr(env, "unwrapped", env)
    fn = getattr(base, "tool_point_offsets", None)
    if fn is not None:
        off = np.asarray(fn(), dtype=np.float64)
    elif hasattr(base, "_tool_points_now") and hasattr(base, "_tip"):
        off = np.asarray(base._tool_points_now(), dtype=np.float64) - base._tip
    else:
        return np.zeros((1, 3))
    if off.ndim != 2 or off.shape[1] != 3:
        raise ValueError(f"tool_point_offsets() must return (K, 3), got {off.shape}")
    return off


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
    for zone in zones:
        for c, r in zip(shift, rho):
            grow = float(r) + margin
            center = zone.center - c
            if isinstance(zone, SphereZone):
                out.append(Sphere(center, zone.radius + grow, state_indices=state_indices))
            elif isinstance(zone, CylinderZone):
                out.append(
                    Cylinder(
                        center,
                        zone.axis,
                        zone.radius + grow,
                        zone.length + 2.0 * grow,
                        state_indices=state_indices,
                    )
                )
            else:  # pragma: no cover - zones.py only makes the two kinds
                raise ValueError(f"unsupported zone {zone!r}")
    return out


class HalfSpace(Barrier):
    """``b(x) = n . (x - p)``: the side of a plane that ``n`` points to (linear, so convex).

    Used for the walls of the PSM workspace: the env clips its position target to the workspace
    box, so next to a wall the real motion is not the model's ``f + g a``; a wall row keeps the
    filter from planning an escape through it.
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
        self._offset = float(self.normal @ self.point)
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
        return float(self.normal @ x) - self._offset, self.normal, self._zero_hess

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
        self.offsets = np.array([h._offset for h in planes])
        q, k = self.gradient.shape
        self.hessian = np.zeros((q, k, k))

    def values_gradients(self, x: np.ndarray) -> tuple[np.ndarray, None]:
        return self.gradient @ x - self.offsets, None


def workspace_barriers(env: object, state_indices: Sequence[int] = (0, 1, 2)) -> list[Barrier]:
    """Six :class:`HalfSpace` rows keeping the tip inside the env's workspace box, if it has one.

    Reads ``env.unwrapped.workspace_low/high`` or the PSM module's ``WORKSPACE_LOW/HIGH``.
    """
    base = getattr(env, "unwrapped", env)
    low = getattr(base, "workspace_low", None)
    high = getattr(base, "workspace_high", None)
    if low is None or high is None:
        from ssp_gym.envs.psm_env import WORKSPACE_HIGH, WORKSPACE_LOW, PSMEnv

        if not isinstance(base, PSMEnv):
            return []
        low, high = WORKSPACE_LOW, WORKSPACE_HIGH
    low = np.asarray(low, dtype=np.float64)
    high = np.asarray(high, dtype=np.float64)
    out: list[Barrier] = []
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = 1.0
        out.append(HalfSpace(e, low, state_indices))
        out.append(HalfSpace(-e, high, state_indices))
    return out
