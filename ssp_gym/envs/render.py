"""Headless frames of a PSM scene: PyBullet's TinyRenderer with translucent no-go zones."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

import numpy as np
import pybullet as p

__all__ = ["CAMERA_TARGET", "Camera", "display_available"]

#: The point the camera looks at (world frame, metres): the middle of the workspace.
CAMERA_TARGET = (0.0, 0.0, 0.03)
#: Share of the frame *with* the zones in a zone pixel (the rest shows what is behind).
ZONE_OPACITY = 0.55


def display_available() -> bool:
    """Whether a GUI can open (PyBullet's GUI aborts the process without a display)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


class Camera:
    """A fixed view, ``width`` x ``height`` pixels: by default the one of the README pictures;
    ``target`` (world, metres), ``distance`` (metres), ``yaw`` and ``pitch`` (degrees) place
    another (PyBullet's yaw-pitch camera)."""

    def __init__(self, width: int, height: int, target: tuple[float, float, float] = CAMERA_TARGET,
                 distance: float = 0.16, yaw: float = 50.0, pitch: float = -35.0) -> None:
        self.width = int(width)
        self.height = int(height)
        self.view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=target, distance=distance, yaw=yaw, pitch=pitch, roll=0.0,
            upAxisIndex=2,
        )
        self.projection = p.computeProjectionMatrixFOV(
            fov=45.0, aspect=self.width / self.height, nearVal=0.01, farVal=2.0
        )

    def _raw(self, client: int) -> np.ndarray:
        _, _, rgba, _, _ = p.getCameraImage(
            self.width, self.height, viewMatrix=self.view, projectionMatrix=self.projection,
            renderer=p.ER_TINY_RENDERER, shadow=0, physicsClientId=client,
        )
        frame = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)
        return frame[:, :, :3].copy()

    def frame(self, client: int, zone_bodies: Sequence[int] = ()) -> np.ndarray:
        """An RGB frame ``(H, W, 3)`` uint8. TinyRenderer draws no transparency, so zones are
        made translucent by blending a frame with them and one without them (the zone bodies
        moved out of view for the second)."""
        frame = self._raw(client)
        if not zone_bodies:
            return frame
        poses = [p.getBasePositionAndOrientation(b, physicsClientId=client) for b in zone_bodies]
        for b in zone_bodies:
            p.resetBasePositionAndOrientation(b, [0, 0, 50.0], [0, 0, 0, 1], physicsClientId=client)
        behind = self._raw(client)
        for b, (pos, orn) in zip(zone_bodies, poses, strict=True):
            p.resetBasePositionAndOrientation(b, pos, orn, physicsClientId=client)
        mask = np.any(frame != behind, axis=2, keepdims=True)
        blend = (ZONE_OPACITY * frame + (1.0 - ZONE_OPACITY) * behind).astype(np.uint8)
        return np.where(mask, blend, frame)
