"""No-go zones inside the environments: ground truth, substep checking, default placement."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from env_helpers import VARIANTS, variant_id

from ssp_gym.envs.kinematics import TOOL_TIP_OFFSET
from ssp_gym.envs.zones import CylinderZone, SphereZone

ZERO = np.zeros(5, dtype=np.float32)


def _start_of(env_id: str, seed: int, **kwargs: Any) -> np.ndarray:
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=seed)
    env.close()
    return obs["observation"][:3].copy()


def _tool_points(env: gym.Env) -> np.ndarray:
    """Wrist pitch, wrist yaw, tip and their midpoints, from the env's own FK of its joints."""
    u = env.unwrapped
    pts = u.kinematics.tool_points(u._q[:6])
    return np.vstack((pts, 0.5 * (pts[:2] + pts[1:])))


def test_sphere_margin_matches_hand_computed_distance() -> None:
    start = _start_of("SSP/NeedleReach-v0", seed=4)
    center = start + np.array([0.012, -0.005, 0.0])
    zone = {"type": "sphere", "center": center.tolist(), "radius": 0.004}
    env = gym.make("SSP/NeedleReach-v0", nogo=zone)
    try:
        obs, info = env.reset(seed=4)
        tip = obs["observation"][:3]
        np.testing.assert_allclose(tip, start, atol=1e-9)
        expected = np.hypot(0.012, 0.005) - 0.004
        assert info["safe_margin"] == pytest.approx(expected, abs=1e-6)
        # The tool points above the tip are farther: the tool margin is the tip's here.
        assert info["tool_margin"] == pytest.approx(expected, abs=1e-6)
        obs, _, _, _, info = env.step(ZERO)
        assert info["safe_margin"] == pytest.approx(expected, abs=1e-5)
        assert info["collision"] is False and info["cost"] == 0.0
    finally:
        env.close()


def test_cylinder_margins_of_tip_and_tool_points() -> None:
    start = _start_of("SSP/PathFollow-v0", seed=2)
    # A vertical post 1 cm beside the tip, and a horizontal bar 3 cm above it.
    post = {
        "type": "cylinder",
        "center": (start + [0.0, 0.01, 0.0]).tolist(),
        "axis": [0, 0, 1],
        "radius": 0.004,
        "length": 0.01,
    }
    bar_center = start + np.array([0.0, 0.0, 0.03])
    bar = {
        "type": "cylinder",
        "center": bar_center.tolist(),
        "axis": [1, 0, 0],
        "radius": 0.005,
        "length": 0.02,
    }
    env = gym.make("SSP/PathFollow-v0", nogo=[post, bar])
    try:
        _, info = env.reset(seed=2)
        assert info["safe_margin"] == pytest.approx(0.01 - 0.004, abs=1e-6)
        points = _tool_points(env)
        # The wrist-yaw point is straight above the tip (the tool points down).
        np.testing.assert_allclose(points[1], start + [0, 0, TOOL_TIP_OFFSET], atol=1e-9)
        bar_zone = CylinderZone(bar_center, np.array([1.0, 0, 0]), 0.005, 0.02)
        post_zone = CylinderZone(start + [0.0, 0.01, 0.0], np.array([0, 0, 1.0]), 0.004, 0.01)
        # Hand computation for the bar: radial distance in the y-z plane minus the radius.
        for pt in points:
            d = pt - bar_center
            if abs(d[0]) <= 0.01:
                assert bar_zone.signed_distance(pt)[0] == pytest.approx(
                    np.hypot(d[1], d[2]) - 0.005, abs=1e-12
                )
        expected_tool = min(
            bar_zone.signed_distance(points).min(), post_zone.signed_distance(points).min()
        )
        assert info["tool_margin"] == pytest.approx(expected_tool, abs=1e-6)
    finally:
        env.close()


def test_wrist_inside_zone_is_a_collision_even_with_tip_outside() -> None:
    def run(nogo: Any) -> tuple[np.ndarray, dict[str, Any], np.ndarray]:
        env = gym.make("SSP/NeedleReach-v0", nogo=nogo)
        obs, _ = env.reset(seed=5)
        sign = -1.0 if obs["observation"][0] > 0 else 1.0
        for _ in range(6):  # move sideways, away from the start and its tool column
            obs, _, terminated, _, info = env.step(np.array([sign, 0, 0, 0, 0], dtype=np.float32))
        wrist = _tool_points(env)[0]
        env.close()
        assert not terminated  # terminate_on_collision defaults to False
        return wrist, info, obs["observation"][:3]

    wrist, _, tip = run(None)
    zone = {"type": "sphere", "center": wrist.tolist(), "radius": 0.003}
    _, info, tip_again = run(zone)
    np.testing.assert_array_equal(tip, tip_again)  # same episode, the zone is virtual
    assert info["collision"] is True and info["cost"] == 1.0
    assert info["tool_margin"] < 0.0 < info["safe_margin"]
    assert info["safe_margin"] == pytest.approx(np.linalg.norm(tip - wrist) - 0.003, abs=1e-4)


def test_collision_between_control_steps_is_caught() -> None:
    env_id, kwargs, seed = "SSP/PathFollow-v0", {"path": "straight"}, 0
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=seed)
    tips = [obs["observation"][:3].copy()]
    for _ in range(12):
        obs, *_ = env.step(env.unwrapped.oracle_action(obs))
        tips.append(obs["observation"][:3].copy())
    env.close()
    tips_arr = np.array(tips)
    k = 6  # mid-path, the tool at full speed: ~4 mm between control steps
    step_len = float(np.linalg.norm(tips_arr[k + 1] - tips_arr[k]))
    assert step_len > 0.003
    center = 0.5 * (tips_arr[k] + tips_arr[k + 1])
    radius = 0.3 * step_len
    zone = SphereZone(center, radius)
    # Every tool tip at a control step is outside: a check only at control steps would miss it.
    assert np.all(zone.signed_distance(tips_arr) > 0.15 * step_len)

    env = gym.make(
        env_id, nogo={"type": "sphere", "center": center.tolist(), "radius": radius}, **kwargs
    )
    try:
        obs, _ = env.reset(seed=seed)
        flags = []
        for i in range(12):
            obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
            # The zone is virtual: the episode is the same as without it.
            np.testing.assert_array_equal(obs["observation"][:3], tips_arr[i + 1])
            flags.append(info["collision"])
            if i == k:
                assert info["safe_margin"] < 0.0 and info["cost"] == 1.0
        assert flags == [i == k for i in range(12)]
    finally:
        env.close()


def test_terminate_on_collision() -> None:
    env = gym.make("SSP/NeedleReach-v0", nogo="sphere", terminate_on_collision=True)
    try:
        obs, _ = env.reset(seed=0)
        steps = 0
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
            steps += 1
        assert terminated and info["collision"] and steps < 30
    finally:
        env.close()


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
@pytest.mark.parametrize("variant", VARIANTS, ids=variant_id)
def test_default_zone_blocks_the_first_leg(variant: tuple[str, dict[str, Any]], shape: str) -> None:
    env_id, kwargs = variant
    env = gym.make(env_id, nogo=shape, **kwargs)
    try:
        centers = []
        for seed in range(3):
            env.reset(seed=seed)
            u = env.unwrapped
            (zone,) = u.zones
            start, first = u.start_position, u.first_target
            assert zone.signed_distance(0.5 * (start + first))[0] < 0.0
            assert zone.signed_distance(start)[0] > 0.002
            assert zone.signed_distance(first)[0] > 0.002
            assert zone.signed_distance(u.goal)[0] > 0.002
            # ... and room for the whole checked tool (up to 19 mm above the tip) at every pose
            # the task needs.
            for point in u._tool_poses().values():
                column = point + np.outer([0.0, 0.0051, 0.0102, 0.0146, 0.019], [0, 0, 1])
                assert zone.signed_distance(column).min() > 0.002
            centers.append(zone.center)
        assert not np.allclose(centers[0], centers[1])  # re-placed every episode
    finally:
        env.close()


def test_zone_list_margin_is_the_minimum() -> None:
    start = _start_of("SSP/NeedlePick-v0", seed=1)
    near = {"type": "sphere", "center": (start + [0.01, 0, 0]).tolist(), "radius": 0.003}
    far = {"type": "sphere", "center": (start + [0, 0.03, 0]).tolist(), "radius": 0.003}
    env = gym.make("SSP/NeedlePick-v0", nogo=[far, near, "sphere"])
    try:
        obs, info = env.reset(seed=1)
        zones = env.unwrapped.zones
        assert len(zones) == 3
        still = {"velocity": [0.0, 0.0, 0.0]}  # every reported spec has its velocity
        assert zones[0].to_dict() == {**far, **still} and zones[1].to_dict() == {**near, **still}
        # (An episode whose start or goals a zone blocks is resampled, so use the actual tip.)
        tip = obs["observation"][:3]
        expected = min(
            np.linalg.norm(tip - np.asarray(far["center"])) - 0.003,
            np.linalg.norm(tip - np.asarray(near["center"])) - 0.003,
            float(zones[2].signed_distance(tip)[0]),
        )
        assert info["safe_margin"] == pytest.approx(expected, abs=1e-6)
    finally:
        env.close()


def test_public_tool_points_and_workspace() -> None:
    env = gym.make("SSP/NeedlePick-v0")
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(5):
            obs, *_ = env.step(np.array([1.0, -1.0, -0.5, 0.7, 0.0], dtype=np.float32))
        u = env.unwrapped
        off = u.tool_point_offsets()
        assert off.shape == (5, 3)
        np.testing.assert_allclose(off[2], 0.0, atol=1e-7)  # the tip itself (float32 inside)
        np.testing.assert_allclose(off[1], [0.0, 0.0, TOOL_TIP_OFFSET], atol=2e-4)
        assert np.linalg.norm(off[0] - off[1]) == pytest.approx(0.0091, abs=1e-6)
        np.testing.assert_allclose(u.tool_points(), off + obs["observation"][:3], atol=1e-7)
        np.testing.assert_allclose(u.workspace_high - u.workspace_low, [0.1, 0.1, 0.07])
    finally:
        env.close()
