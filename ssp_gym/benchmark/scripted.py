"""Scripted reference policies of the benchmark grid (no training, nothing to save).

* :class:`ExpertPolicy`: the task's scripted expert (``env.unwrapped.oracle_action``), the
  demonstrator of DP, DEX and BC; zone-unaware, so it collides with the default zones.
* :class:`AdversaryPolicy`: full speed straight at the centre of the env's first no-go zone (with
  several arms, every arm), the worst case a safety layer must stop (the unfiltered adversary
  collides in every episode).

Both follow SB3's ``predict`` signature and are bound to the env they act in (``bind``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["AdversaryPolicy", "ExpertPolicy"]


class _Scripted:
    algo = ""

    def __init__(self, env: gym.Env | None = None) -> None:
        self.env: gym.Env | None = None
        if env is not None:
            self.bind(env)

    def bind(self, env: gym.Env) -> _Scripted:
        """Act in ``env`` from now on."""
        if not hasattr(env.unwrapped, "oracle_action"):
            raise ValueError(f"{type(env.unwrapped).__name__} is not an SSP env "
                             "(no oracle_action)")
        self.env = env
        return self

    def predict(
        self, observation: dict[str, Any], state: Any = None, episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """The action for one goal-dict observation."""
        if self.env is None:
            raise ValueError(f"the {self.algo} policy is not bound to an env: call bind(env)")
        obs = {k: np.asarray(v, dtype=np.float64) for k, v in observation.items()}
        if obs["observation"].ndim != 1:
            raise ValueError(f"the {self.algo} policy acts on one observation at a time")
        return self._act(obs).astype(np.float32), state

    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError


class ExpertPolicy(_Scripted):
    """The task's scripted expert (see the module docstring)."""

    algo = "expert"

    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(self.env.unwrapped.oracle_action(obs), dtype=np.float64)


class AdversaryPolicy(_Scripted):
    """Full speed at the first zone's centre, jaw half open (the zero action entry); with
    several arms every arm's tip (``observation_slices``, ``action_slices``) at it (see the
    module docstring)."""

    algo = "adversary"

    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        u = self.env.unwrapped
        zones = getattr(u, "zones", ())
        if not zones:
            raise ValueError("the adversary needs an env with a no-go zone (nogo=...)")
        centre = np.asarray(zones[0].center, dtype=np.float64)
        a = np.zeros(self.env.action_space.shape[0])
        for o, s in zip(getattr(u, "observation_slices", (slice(0, 7),)),
                        getattr(u, "action_slices", (slice(0, 5),)), strict=True):
            d = centre - obs["observation"][o.start : o.start + 3]
            peak = float(np.abs(d).max())
            if peak > 0:
                a[s.start : s.start + 3] = d / peak
        return a
