"""A 3-D point mass that is not an SSP env, for the wrapper tests: ``xdot = gain * a``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

CENTER = np.array([0.5, 0.0, 0.0])
RADIUS = 0.2


class GainPointMass(gym.Env):
    """``xdot = gain * a`` with 20 substeps per 0.1 s control step; ``info["collision"]`` when
    the point is inside the sphere (``CENTER``, ``RADIUS``) at any substep (ground truth)."""

    def __init__(self, gain: float = 1.0):
        self.observation_space = gym.spaces.Box(-10, 10, (3,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float64)
        self.control_dt = 0.1
        self.gain = gain

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.05, 0.05, 3)
        return self.x.copy(), {}

    def step(self, action):
        hit = False
        for _ in range(20):
            self.x = self.x + self.control_dt / 20 * self.gain * np.clip(action, -1, 1)
            hit |= bool(np.linalg.norm(self.x - CENTER) < RADIUS)
        return self.x.copy(), 0.0, False, False, {"collision": hit}
