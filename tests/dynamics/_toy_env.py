"""A tiny goal-dict environment with an ``oracle_action`` (stands in for the PSM tasks)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ToyReachEnv(gym.Env):
    """A 3-D point with a held pose ``[x, y, z, roll, pitch, yaw, jaw]`` moving to a goal.

    ``observation`` = pose (6) + jaw (1) + goal (3); action ``Box(-1, 1, (5,))`` =
    ``[dx, dy, dz, dyaw, jaw]`` scaled by ``0.01`` m / ``0.05`` rad per step with a first-order
    lag (so ``sdot ~ g a`` with lag, like the servoed PSM).
    """

    metadata: dict[str, Any] = {"render_modes": []}
    control_dt = 0.1

    def __init__(self, nogo: Any = None) -> None:
        self.nogo = nogo
        obs_box = spaces.Box(-10.0, 10.0, (10,), np.float64)
        goal_box = spaces.Box(-10.0, 10.0, (3,), np.float64)
        self.observation_space = spaces.Dict(
            {"observation": obs_box, "achieved_goal": goal_box, "desired_goal": goal_box}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (5,), np.float32)
        self._pose = np.zeros(7)
        self._vel = np.zeros(4)
        self._goal = np.zeros(3)

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": np.concatenate([self._pose, self._goal]),
            "achieved_goal": self._pose[:3].copy(),
            "desired_goal": self._goal.copy(),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pose = np.zeros(7)
        self._pose[:3] = self.np_random.uniform(-0.05, 0.05, 3)
        self._pose[5] = self.np_random.uniform(-0.5, 0.5)
        self._goal = self.np_random.uniform(-0.1, 0.1, 3)
        self._vel = np.zeros(4)
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        target = np.concatenate([a[:3] * 0.1, a[3:4] * 0.5])  # velocity command
        self._vel += 0.7 * (target - self._vel)  # lag
        self._pose[:3] += self._vel[:3] * self.control_dt
        self._pose[5] = (self._pose[5] + self._vel[3] * self.control_dt + np.pi) % (
            2 * np.pi
        ) - np.pi
        self._pose[6] = a[4]
        dist = float(np.linalg.norm(self._pose[:3] - self._goal))
        return self._obs(), -dist, False, False, {"is_success": dist < 0.005}

    def plant_config(self) -> dict[str, float]:
        """The settings a dynamics model of this env depends on (as the PSM envs report)."""
        return {"control_dt": self.control_dt, "gain": 0.1, "lag": 0.7}

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        delta = obs["desired_goal"] - obs["achieved_goal"]
        a = np.zeros(5)
        a[:3] = np.clip(delta / 0.03, -1, 1)
        a[3] = 0.3 * np.sin(3 * obs["observation"][0])
        return a


def register_toy() -> str:
    """Register ``SSPTest/ToyReach-v0`` (idempotent) and return the id."""
    env_id = "SSPTest/ToyReach-v0"
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=f"{__name__}:ToyReachEnv", max_episode_steps=100)
    return env_id
