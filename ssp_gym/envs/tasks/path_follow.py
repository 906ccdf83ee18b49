"""``SSP/PathFollow-v0``: follow a straight, circular or triangular reference path."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from ssp_gym.envs.psm_env import PSMEnv

#: Accepted values of the ``path`` argument.
PATH_NAMES = ("straight", "circular", "triangular")
#: Straight path length, metres.
STRAIGHT_LENGTH = 0.07
#: Circle radius and swept angle (a 330 degree arc, so its end differs from its start).
CIRCLE_RADIUS = 0.025
CIRCLE_SWEEP = math.radians(330.0)
#: Circumradius of the equilateral triangle; the path runs A -> B -> C and 80 % of C -> A.
TRIANGLE_RADIUS = 0.025
TRIANGLE_LAST_EDGE = 0.8
#: Waypoint spacing of the dense reference path, metres.
WAYPOINT_SPACING = 0.001
#: The expert (and the observation) look this far ahead of the current progress, metres.
LOOKAHEAD = 0.006
#: Progress only moves within this window around its current value (the path may come close
#: to itself), metres behind and ahead.
PROGRESS_WINDOW = (0.01, 0.02)


def _resample(corners: np.ndarray, spacing: float) -> np.ndarray:
    """Dense waypoints every ``spacing`` metres along the polyline through ``corners``."""
    pts = [corners[0]]
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        pts.extend(a + t * (b - a))
    return np.asarray(pts)


def _nearest_on_polyline(
    path: np.ndarray, arclen: np.ndarray, point: np.ndarray, lo: int = 0, hi: int | None = None
) -> tuple[float, float]:
    """Distance from ``point`` to the polyline segments ``lo..hi`` and the arc length there."""
    a = path[lo:hi][:-1]
    b = path[lo:hi][1:]
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(denom, 1e-18), 0.0, 1.0)
    proj = a + t[:, None] * ab
    d = np.linalg.norm(proj - point, axis=1)
    k = int(np.argmin(d))
    s0 = arclen[lo:hi]
    return float(d[k]), float(s0[k] + t[k] * (s0[k + 1] - s0[k]))


class PathFollowEnv(PSMEnv):
    """Follow a reference path with the tool tip.

    Args:
        path: ``"straight"`` (7 cm line), ``"circular"`` (330 degree arc of radius 2.5 cm) or
            ``"triangular"`` (equilateral triangle of circumradius 2.5 cm, A -> B -> C and 80 %
            of the way back to A). Position, orientation (and direction of travel) are random
            per episode; the tool starts at the path's start.
        **kwargs: see :class:`~ssp_gym.envs.psm_env.PSMEnv`.

    Observation: ``[x, y, z, roll, pitch, yaw, jaw]`` then the look-ahead waypoint (3), the
    look-ahead waypoint relative to the tip (3), the progress along the path as a fraction (1) and
    the current tracking deviation (1). Achieved goal: the tip; desired goal: the path's end.
    ``info["tracking_deviation"]`` is the distance (metres) from the tip to the nearest point of
    the path; ``info["progress"]`` the fraction of the path covered. Success: progress at the end
    (within 5 mm of arc length) and the tip within 5 mm of the end. ``compute_reward`` (for HER)
    rewards only the distance to the end. The jaw action is ignored.

    The default zone sits on the straight segment from the start to the first target: the path's
    end for ``"straight"``, the point a quarter turn along the arc for ``"circular"``, the second
    corner for ``"triangular"`` -- all segments the path runs along or close to.
    """

    task_obs_dim: ClassVar[int] = 8

    def __init__(self, path: str = "straight", **kwargs: Any) -> None:
        if path not in PATH_NAMES:
            raise ValueError(f"unknown path {path!r}; use one of {list(PATH_NAMES)}")
        self.path_name = path
        self._path = np.zeros((2, 3))
        self._arclen = np.zeros(2)
        self._progress = 0.0
        self._deviation = 0.0
        super().__init__(**kwargs)

    def _sample_episode(self, rng: np.random.Generator) -> None:
        center = np.array([*rng.uniform(-0.015, 0.015, size=2), rng.uniform(0.02, 0.05)])
        theta = float(rng.uniform(-math.pi, math.pi))
        if self.path_name == "straight":
            direction = np.array([math.cos(theta), math.sin(theta), rng.uniform(-0.15, 0.15)])
            direction /= np.linalg.norm(direction)
            half = 0.5 * STRAIGHT_LENGTH * direction
            corners = np.stack((center - half, center + half))
            first = corners[1]
        elif self.path_name == "circular":
            center[:2] = rng.uniform(-0.02, 0.02, size=2)
            sense = 1.0 if rng.uniform() < 0.5 else -1.0
            n = int(math.ceil(CIRCLE_RADIUS * CIRCLE_SWEEP / WAYPOINT_SPACING))
            phi = theta + sense * np.linspace(0.0, CIRCLE_SWEEP, n + 1)
            corners = center + CIRCLE_RADIUS * np.stack(
                (np.cos(phi), np.sin(phi), np.zeros_like(phi)), axis=1
            )
            quarter = theta + sense * math.pi / 2
            first = center + CIRCLE_RADIUS * np.array([math.cos(quarter), math.sin(quarter), 0.0])
        else:
            center[:2] = rng.uniform(-0.02, 0.02, size=2)
            ang = theta + np.array([0.0, 2.0, 4.0]) * math.pi / 3
            v = center + TRIANGLE_RADIUS * np.stack((np.cos(ang), np.sin(ang), np.zeros(3)), axis=1)
            end = v[2] + TRIANGLE_LAST_EDGE * (v[0] - v[2])
            corners = np.stack((v[0], v[1], v[2], end))
            first = v[1]
        self._path = _resample(corners, WAYPOINT_SPACING)
        seg = np.linalg.norm(np.diff(self._path, axis=0), axis=1)
        self._arclen = np.concatenate(([0.0], np.cumsum(seg)))
        self.path_length = float(self._arclen[-1])
        self.start_position = self._path[0].copy()
        self.start_yaw = 0.0
        self.goal = self._path[-1].copy()
        self.first_target = first
        self._progress = 0.0
        self._deviation = 0.0

    def _protected_points(self) -> dict[str, np.ndarray]:
        return {"start": self.start_position, "path end": self.goal}

    def _tool_poses(self) -> dict[str, np.ndarray]:
        return self._protected_points()

    def _point_at(self, s: float) -> np.ndarray:
        s = min(max(s, 0.0), self.path_length)
        k = int(np.searchsorted(self._arclen, s, side="right")) - 1
        k = min(k, len(self._path) - 2)
        t = (s - self._arclen[k]) / max(self._arclen[k + 1] - self._arclen[k], 1e-18)
        return self._path[k] + t * (self._path[k + 1] - self._path[k])

    def _after_step(self) -> None:
        lo_s = self._progress - PROGRESS_WINDOW[0]
        hi_s = self._progress + PROGRESS_WINDOW[1]
        lo = max(0, int(np.searchsorted(self._arclen, lo_s)) - 1)
        hi = min(len(self._path), int(np.searchsorted(self._arclen, hi_s)) + 2)
        _, s = _nearest_on_polyline(self._path, self._arclen, self._tip, lo, hi)
        self._progress = max(self._progress, s)
        self._deviation, _ = _nearest_on_polyline(self._path, self._arclen, self._tip)

    def _task_obs(self) -> np.ndarray:
        ahead = self._point_at(self._progress + LOOKAHEAD)
        return np.concatenate(
            (ahead, ahead - self._tip, (self._progress / self.path_length, self._deviation))
        )

    def _is_success(self, achieved: np.ndarray, desired: np.ndarray) -> bool:
        at_end = self._progress >= self.path_length - self.distance_threshold
        return bool(at_end and np.linalg.norm(achieved - desired) <= self.distance_threshold)

    def _extra_info(self) -> dict[str, Any]:
        return {
            "tracking_deviation": self._deviation,
            "progress": self._progress / self.path_length,
        }

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Chase the look-ahead waypoint (a carrot follower), then settle on the end."""
        return self._move_action(obs["observation"][10:13])

    def reference_path(self) -> np.ndarray:
        """The dense path ``(K, 3)``, one waypoint per millimetre, start to end."""
        return self._path.copy()

    def _draw_markers(self) -> None:
        super()._draw_markers()
        for pt in self._path[::4]:
            self._visual_sphere(pt, 0.0006, (0.1, 0.4, 0.95, 0.9))
