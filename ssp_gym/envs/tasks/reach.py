"""``SSP/NeedleReach-v0``: bring the tool tip just above a needle lying on the tray."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from ssp_gym.envs.psm_env import PSMEnv
from ssp_gym.envs.tasks._common import (
    MIN_ROUTE_LENGTH,
    create_box,
    sample_object_xy_yaw,
    sample_start,
)

#: Half extents of the needle (a thin bar), metres.
NEEDLE_HALF_EXTENTS = (0.01, 0.0008, 0.0008)
#: The goal is this high above the tray, over the needle's centre, metres.
REACH_HEIGHT = 0.006


class NeedleReachEnv(PSMEnv):
    """Reach a point ``REACH_HEIGHT`` above the centre of a needle on the tray.

    Observation: ``[x, y, z, roll, pitch, yaw, jaw]`` then the needle position (3) and the goal
    relative to the tip (3). Achieved goal: the tip position. Success: within 5 mm of the goal.
    The jaw action is ignored (jaws stay closed). The expert moves straight to the goal; its
    route is ``start -> goal``, where the default zone sits.
    """

    task_obs_dim: ClassVar[int] = 6

    def _sample_episode(self, rng: np.random.Generator) -> None:
        while True:
            xy, yaw = sample_object_xy_yaw(rng)
            start = sample_start(rng)
            goal = np.array([xy[0], xy[1], REACH_HEIGHT])
            if np.linalg.norm(goal - start) >= MIN_ROUTE_LENGTH:
                break
        self.needle_position = np.array([xy[0], xy[1], NEEDLE_HALF_EXTENTS[2]])
        self.needle_yaw = yaw
        self.start_position = start
        self.start_yaw = 0.0
        self.goal = goal
        self.first_target = goal

    def _protected_points(self) -> dict[str, np.ndarray]:
        return {"start": self.start_position, "goal": self.goal, "needle": self.needle_position}

    def _tool_poses(self) -> dict[str, np.ndarray]:
        return {"start": self.start_position, "goal": self.goal}

    def _build_task_scene(self) -> None:
        self._needle = create_box(
            self._client,
            NEEDLE_HALF_EXTENTS,
            self.needle_position,
            self.needle_yaw,
            0.0,
            (0.8, 0.8, 0.85, 1.0),
        )

    def _task_obs(self) -> np.ndarray:
        return np.concatenate((self.needle_position, self.goal - self._tip))

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Straight to the goal at full speed, then hold."""
        return self._move_action(obs["desired_goal"] - obs["achieved_goal"])

    def reference_path(self) -> np.ndarray:
        """The expert's route: ``[start, goal]``."""
        return np.stack((self.start_position, self.goal))
