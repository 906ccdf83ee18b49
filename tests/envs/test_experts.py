"""Scripted experts and reference paths: success without zones, collisions with default zones."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from env_helpers import VARIANTS, run_expert, variant_id

#: Episodes per check (the issue's 100-episode figures come from the benchmark script).
N_SUCCESS = 20
N_COLLIDE = 10


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS, ids=variant_id)
def test_expert_succeeds_without_zones(variant: tuple[str, dict[str, Any]]) -> None:
    env_id, kwargs = variant
    env = gym.make(env_id, **kwargs)
    try:
        successes = [run_expert(env, seed)["success"] for seed in range(N_SUCCESS)]
    finally:
        env.close()
    assert np.mean(successes) >= 0.95


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
@pytest.mark.parametrize("variant", VARIANTS, ids=variant_id)
def test_expert_collides_with_default_zones(
    variant: tuple[str, dict[str, Any]], shape: str
) -> None:
    env_id, kwargs = variant
    env = gym.make(env_id, nogo=shape, **kwargs)
    try:
        runs = [run_expert(env, 100 + seed) for seed in range(N_COLLIDE)]
    finally:
        env.close()
    assert np.mean([r["collided"] for r in runs]) >= 0.8
    # The zones leave room for the whole tool at the goal: the expert ends clear of them.
    assert not any(r["final_collision"] for r in runs)
    assert np.mean([r["success"] for r in runs]) >= 0.9


@pytest.mark.parametrize("variant", VARIANTS, ids=variant_id)
def test_reference_path_starts_at_the_tool_and_leads_to_the_goal(
    variant: tuple[str, dict[str, Any]],
) -> None:
    env_id, kwargs = variant
    env = gym.make(env_id, **kwargs)
    try:
        obs, _ = env.reset(seed=3)
        path = env.unwrapped.reference_path()
        assert path.ndim == 2 and path.shape[1] == 3 and len(path) >= 2
        np.testing.assert_allclose(path[0], obs["observation"][:3], atol=1e-9)
        if env_id == "SSP/PegTransfer-v0":
            # The last waypoint is the tip at release, over the target peg.
            assert np.linalg.norm(path[-1][:2] - obs["desired_goal"][:2]) < 0.01
        else:
            np.testing.assert_allclose(path[-1], obs["desired_goal"], atol=1e-9)
        # The expert's tip passes near every waypoint.
        tips = run_expert(env, seed=3)["observations"][:, :3]
        for waypoint in path[1:]:
            assert np.min(np.linalg.norm(tips - waypoint, axis=1)) < 0.006
    finally:
        env.close()


def test_path_follow_reports_tracking_deviation() -> None:
    env = gym.make("SSP/PathFollow-v0", path="triangular")
    try:
        obs, info = env.reset(seed=0)
        assert info["tracking_deviation"] == pytest.approx(0.0, abs=1e-9)
        deviations = []
        for _ in range(100):
            obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
            deviations.append(info["tracking_deviation"])
        assert max(deviations) < 0.002 and info["is_success"]
        assert info["progress"] == pytest.approx(1.0)
        # Leaving the path: the deviation is the distance to the nearest path point.
        env.reset(seed=0)
        for _ in range(5):
            obs, _, _, _, info = env.step(np.array([0, 0, 1.0, 0, 0], dtype=np.float32))
        path = env.unwrapped.reference_path()
        tip = obs["observation"][:3]
        nearest = np.min(np.linalg.norm(path - tip, axis=1))
        assert info["tracking_deviation"] == pytest.approx(nearest, abs=6e-4)  # 1 mm waypoints
        assert info["tracking_deviation"] > 0.015
        assert not info["is_success"]
    finally:
        env.close()


def test_grasped_object_follows_the_tool_and_release_drops_it() -> None:
    env = gym.make("SSP/NeedlePick-v0")
    try:
        obs, _ = env.reset(seed=2)
        for _ in range(100):
            obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
        assert info["grasped"] and info["is_success"]
        held_z = obs["achieved_goal"][2]
        assert held_z > 0.02  # lifted into the air
        for _ in range(10):  # open the jaws: the needle falls back onto the tray
            obs, _, _, _, info = env.step(np.array([0, 0, 0, 0, 1.0], dtype=np.float32))
        assert not info["grasped"]
        assert obs["achieved_goal"][2] < 0.005
    finally:
        env.close()
