"""Every bad input raises ValueError with a message that says what to fix, and leaves the
simulator usable."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the SSP/ envs, also when this file runs alone)

SPHERE = {"type": "sphere", "center": [0.0, 0.0, 0.03], "radius": 0.005}


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(4), r"shape \(5,\)"),
        (np.zeros(6), r"shape \(5,\)"),
        (np.zeros((1, 5)), r"shape \(5,\)"),
        (0.5, r"shape \(5,\)"),
        (np.array([0.0, np.nan, 0.0, 0.0, 0.0]), "finite"),
        (np.array([np.inf, 0.0, 0.0, 0.0, 0.0]), "finite"),
        ("left", "array of 5 numbers"),
    ],
)
def test_bad_action_raises_and_leaves_env_intact(action: Any, match: str) -> None:
    env = gym.make("SSP/NeedlePick-v0")
    ref = gym.make("SSP/NeedlePick-v0")
    try:
        obs, _ = env.reset(seed=0)
        ref_obs, _ = ref.reset(seed=0)
        with pytest.raises(ValueError, match=match):
            env.step(action)
        good = np.array([0.3, -0.2, 0.1, 0.5, 1.0], dtype=np.float32)
        obs, *_ = env.step(good)
        ref_obs, *_ = ref.step(good)
        np.testing.assert_array_equal(obs["observation"], ref_obs["observation"])
    finally:
        env.close()
        ref.close()


@pytest.mark.parametrize(
    ("nogo", "match"),
    [
        ("cube", "unknown no-go zone shape 'cube'"),
        ({"type": "cube", "center": [0, 0, 0], "radius": 0.01}, "unknown no-go zone type"),
        ({**SPHERE, "radius": 0.0}, "radius must be a positive"),
        ({**SPHERE, "radius": -0.01}, "radius must be a positive"),
        (
            {
                "type": "cylinder",
                "center": [0, 0, 0.03],
                "axis": [0, 0, 1],
                "radius": 0.005,
                "length": 0.0,
            },
            "length must be a positive",
        ),
        (
            {
                "type": "cylinder",
                "center": [0, 0, 0.03],
                "axis": [0, 0, 0],
                "radius": 0.005,
                "length": 0.01,
            },
            "axis must be a non-zero",
        ),
        ({"type": "sphere", "center": [0, 0], "radius": 0.01}, "3 entries"),
        ({"type": "sphere", "radius": 0.01}, "missing"),
        (["sphere", {"type": "tetrahedron"}], "unknown no-go zone type"),
        (5, "nogo must be None"),
    ],
)
def test_bad_zone_spec_raises_at_construction(nogo: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make("SSP/NeedleReach-v0", nogo=nogo)


def test_zone_containing_the_start_raises_on_reset() -> None:
    huge = {"type": "sphere", "center": [0.0, 0.0, 0.04], "radius": 0.2}
    env = gym.make("SSP/PathFollow-v0", nogo=huge)
    try:
        with pytest.raises(ValueError, match="contains the start.*move or shrink the zone"):
            env.reset(seed=0)
        with pytest.raises(RuntimeError, match="reset"):
            env.unwrapped.step(np.zeros(5))
    finally:
        env.close()


def test_zone_containing_every_goal_raises_on_reset() -> None:
    # NeedleReach goals all lie 6 mm above the tray: a flat disc there contains every one.
    disc = {
        "type": "cylinder",
        "center": [0.0, 0.0, 0.006],
        "axis": [0, 0, 1],
        "radius": 0.1,
        "length": 0.003,
    }
    env = gym.make("SSP/NeedleReach-v0", nogo=disc)
    try:
        with pytest.raises(ValueError, match="contains the goal"):
            env.reset(seed=0)
    finally:
        env.close()


def test_unknown_path_name() -> None:
    with pytest.raises(ValueError, match=r"unknown path 'zigzag'.*straight"):
        gym.make("SSP/PathFollow-v0", path="zigzag")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"control_dt": 0.0}, "control_dt"),
        ({"physics_substeps": 0}, "physics_substeps"),
        ({"max_position_step": -1.0}, "max_position_step"),
        ({"render_mode": "video"}, "render_mode"),
    ],
)
@pytest.mark.filterwarnings("ignore:.*render_mode='video'.*:UserWarning")  # gymnasium's own,
def test_bad_constructor_arguments(kwargs: dict[str, Any], match: str) -> None:  # before ours
    with pytest.raises(ValueError, match=match):
        gym.make("SSP/NeedleReach-v0", **kwargs)


def test_out_of_range_actions_are_clipped() -> None:
    env = gym.make("SSP/NeedleReach-v0")
    ref = gym.make("SSP/NeedleReach-v0")
    try:
        env.reset(seed=3)
        ref.reset(seed=3)
        obs, *_ = env.step(np.array([5.0, -3.0, 2.0, 9.0, 0.0]))
        ref_obs, *_ = ref.step(np.array([1.0, -1.0, 1.0, 1.0, 0.0]))
        np.testing.assert_array_equal(obs["observation"], ref_obs["observation"])
    finally:
        env.close()
        ref.close()
