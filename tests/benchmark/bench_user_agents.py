"""Agents a user brings to the benchmark (imported by factory specs in the tests)."""

from __future__ import annotations

from typing import Any

import numpy as np


def straight_at_goal(env_id: str) -> Any:
    """A plain callable ``obs -> action`` that drives the tool straight at the goal at full
    speed: the default zone blocks that route, so bare it drives through the zone."""

    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        d = obs["desired_goal"] - obs["achieved_goal"]
        a = np.zeros(5)
        a[:3] = d / max(float(np.max(np.abs(d))), 1e-9)
        return a

    return act


class Stalled:
    """An object with SB3's ``predict`` taking only the observation."""

    def predict(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, None]:
        return np.zeros(5, dtype=np.float32), None


def stalled(env_id: str) -> Stalled:
    return Stalled()


def nothing(env_id: str) -> int:
    return 3


NOT_CALLABLE = 5
