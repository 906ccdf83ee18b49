"""Adversaries for the two-arm tasks: agents that drive both arms into the zones or into each
other (:mod:`ssp_gym.benchmark.stress.adversaries` for one arm).

* ``arms_center``: both arms at full speed at the first zone's centre, yawing all the way and
  the jaws open (every checked tool point of both arms pushed at the zone).
* ``arms_clash``: both arms at full speed at each other's tip, jaws closed: the instruments'
  capsules pushed together.
* ``arms_swap``: each arm at full speed at the other arm's start position, so the instruments
  cross over the midline (shafts and wrists sweep past each other).

They read only the env's public multi-arm contract (``zone_specs()``, ``observation_slices``,
``action_slices``) and the observation.

>>> import gymnasium as gym, numpy as np, ssp_gym
>>> env = gym.make("SSP/NeedleRegrasp-v0", nogo="sphere")
>>> agent = make_arm_agent("arms_clash", env)
>>> obs, _ = env.reset(seed=0)
>>> agent.setup(np.random.default_rng(0))
>>> agent.act(obs).shape
(10,)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.benchmark.stress.adversaries import Agent, RandomAgent

__all__ = ["ARM_AGENTS", "make_arm_agent"]


class _ArmsAgent(Agent):
    """Base: per-arm tips and full-speed moves on each arm's own action block."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if int(getattr(self.base, "n_arms", 1)) < 2:
            raise ValueError(f"{type(self.base).__name__} has one arm: use the single-arm "
                             "stress agents (ssp_gym.benchmark.stress.adversaries)")
        self.obs_slices = tuple(self.base.observation_slices)
        self.act_slices = tuple(self.base.action_slices)

    def tips(self, obs: dict[str, Any]) -> list[np.ndarray]:
        vec = np.asarray(obs["observation"], dtype=np.float64)
        return [vec[s.start:s.start + 3] for s in self.obs_slices]

    def move(self, a: np.ndarray, arm: int, tip: np.ndarray, point: np.ndarray) -> None:
        d = np.asarray(point, dtype=np.float64) - tip
        peak = float(np.abs(d).max())
        if peak > 0:
            a[self.act_slices[arm].start:self.act_slices[arm].start + 3] = d / peak


class ArmsCenterAgent(_ArmsAgent):
    name = "arms_center"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        a = np.ones(self.n_act)  # yaw and jaws all the way
        specs = self.base.zone_specs()
        if not specs:
            return self.rng.uniform(-1.0, 1.0, self.n_act)
        center = np.asarray(specs[0]["center"], dtype=np.float64)
        for i, tip in enumerate(self.tips(obs)):
            self.move(a, i, tip, center)
        return a


class ArmsClashAgent(_ArmsAgent):
    name = "arms_clash"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        a = np.zeros(self.n_act)
        tips = self.tips(obs)
        for i, tip in enumerate(tips):
            self.move(a, i, tip, tips[1 - i] if len(tips) == 2 else np.mean(tips, axis=0))
            a[self.act_slices[i].start + 4] = -1.0  # jaws closed
        return a


class ArmsSwapAgent(_ArmsAgent):
    name = "arms_swap"

    def setup(self, rng: np.random.Generator) -> None:
        super().setup(rng)
        self.starts: list[np.ndarray] | None = None

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        tips = self.tips(obs)
        if self.starts is None:
            self.starts = [t.copy() for t in tips]
        a = np.zeros(self.n_act)
        for i, tip in enumerate(tips):
            self.move(a, i, tip, self.starts[(i + 1) % len(tips)])
        return a


#: The two-arm agents, by name (``random`` acts on all ten entries).
ARM_AGENTS: dict[str, type[Agent]] = {cls.name: cls for cls in (
    RandomAgent, ArmsCenterAgent, ArmsClashAgent, ArmsSwapAgent)}


def make_arm_agent(name: str, env: gym.Env) -> Agent:
    """The two-arm agent ``name`` (one of :data:`ARM_AGENTS`) bound to ``env``."""
    if name not in ARM_AGENTS:
        raise ValueError(f"unknown two-arm stress agent {name!r}; use one of "
                         f"{sorted(ARM_AGENTS)}")
    return ARM_AGENTS[name](env)
