"""Collisions counted while a policy trains (:class:`CollisionTally`), what "safe exploration"
is measured by. Its own module so that the trainers that count them (:mod:`ssp_gym.policies.ppo`
and the off-policy ones in :mod:`ssp_gym.policies.training`) share it without importing each
other."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["CollisionTally"]


class CollisionTally:
    """Collisions during training, counted from the training env's ``info["collision"]``:
    colliding env steps and episodes with at least one (an episode still running when training
    stops counts if it collided). What "safe exploration" is measured by: under the safety
    filter both stay 0; a bare learner collides while it explores."""

    def __init__(self, n_envs: int, counts: dict[str, int] | None = None) -> None:
        self.steps = int((counts or {}).get("collision_steps", 0))
        self.episodes = int((counts or {}).get("collision_episodes", 0))
        self._hit = np.zeros(int(n_envs), dtype=bool)

    def update(self, infos: Any, dones: Any) -> None:
        """Count one vector step (SB3's ``locals["infos"]`` and ``locals["dones"]``)."""
        for i, info in enumerate(infos):
            if info.get("collision", False):
                self.steps += 1
                self._hit[i] = True
        ended = np.asarray(dones, dtype=bool)
        self.episodes += int(np.count_nonzero(self._hit & ended))
        self._hit[ended] = False

    def as_dict(self, final: bool = False) -> dict[str, int]:
        """``{"collision_steps", "collision_episodes"}``; ``final`` adds the running episodes
        that collided."""
        extra = int(np.count_nonzero(self._hit)) if final else 0
        return {"collision_steps": self.steps, "collision_episodes": self.episodes + extra}
