"""Helpers shared by the task modules: sampling and simple primitive bodies."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

#: Start region of the tool tip (upper part of the workspace), metres.
START_LOW = np.array([-0.04, -0.04, 0.045])
START_HIGH = np.array([0.04, 0.04, 0.065])
#: Region where objects lie on the tray, metres (x, y).
OBJECT_XY = 0.035
#: Region of goals in the air, metres.
AIR_GOAL_LOW = np.array([-0.04, -0.04, 0.03])
AIR_GOAL_HIGH = np.array([0.04, 0.04, 0.06])
#: The default zone needs room: the start is at least this far from the first target, metres.
MIN_ROUTE_LENGTH = 0.03


def sample_start(rng: np.random.Generator) -> np.ndarray:
    """A tool start position in the upper workspace."""
    return rng.uniform(START_LOW, START_HIGH)


def sample_object_xy_yaw(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A position on the tray and a yaw in ``[-pi/2, pi/2)``."""
    xy = rng.uniform(-OBJECT_XY, OBJECT_XY, size=2)
    return xy, float(rng.uniform(-math.pi / 2, math.pi / 2))


def yaw_quaternion(yaw: float) -> list[float]:
    """Quaternion ``[x, y, z, w]`` of a rotation by ``yaw`` about z."""
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def fold_half_turn(yaw: float) -> float:
    """Map an angle of a symmetric object (a needle, a square) into ``[-pi/2, pi/2)``."""
    return (yaw + math.pi / 2) % math.pi - math.pi / 2


def create_box(
    client: int,
    half_extents: tuple[float, float, float],
    position: np.ndarray,
    yaw: float,
    mass: float,
    rgba: tuple[float, float, float, float],
) -> int:
    """A box body (dynamic if ``mass > 0``) with friction suited to small objects."""
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=client)
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=half_extents, rgbaColor=list(rgba), physicsClientId=client
    )
    body = p.createMultiBody(
        mass, col, vis, list(map(float, position)), yaw_quaternion(yaw), physicsClientId=client
    )
    p.changeDynamics(
        body,
        -1,
        lateralFriction=1.0,
        spinningFriction=0.001,
        rollingFriction=0.0,
        physicsClientId=client,
    )
    return body
