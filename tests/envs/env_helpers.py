"""Shared helpers of the environment tests (imported as a top-level module: pytest puts this
folder on sys.path)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401  (registers the ids)

#: (id, extra kwargs) of every task variant.
VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("SSP/NeedleReach-v0", {}),
    ("SSP/NeedlePick-v0", {}),
    ("SSP/GauzeRetrieve-v0", {}),
    ("SSP/PegTransfer-v0", {}),
    ("SSP/PathFollow-v0", {"path": "straight"}),
    ("SSP/PathFollow-v0", {"path": "circular"}),
    ("SSP/PathFollow-v0", {"path": "triangular"}),
]


def variant_id(v: tuple[str, dict[str, Any]]) -> str:
    env_id, kwargs = v
    name = env_id.split("/")[1].removesuffix("-v0")
    return f"{name}-{kwargs['path']}" if "path" in kwargs else name


def run_expert(env: gym.Env, seed: int) -> dict[str, Any]:
    """One expert episode: final success, any collision, observations."""
    obs, _ = env.reset(seed=seed)
    observations = [obs["observation"]]
    collided = False
    while True:
        obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
        observations.append(obs["observation"])
        collided |= info["collision"]
        if terminated or truncated:
            break
    return {
        "success": bool(info["is_success"]),
        "collided": collided,
        "final_collision": bool(info["collision"]),
        "observations": np.array(observations),
    }
