"""Gymnasium / SB3 API conformance, vector envs, determinism, observation layout, rendering."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from env_helpers import VARIANTS, run_expert, variant_id
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from ssp_gym.envs import kinematics as kin
from ssp_gym.envs.registration import ENV_IDS


@pytest.mark.parametrize("nogo", [None, "sphere", "cylinder"])
@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_gymnasium_and_sb3_checkers(env_id: str, nogo: str | None) -> None:
    env = gym.make(env_id, nogo=nogo, render_mode="rgb_array")
    try:
        with warnings.catch_warnings():
            # No display here: the checker's 'human' instance falls back to headless and says so.
            warnings.filterwarnings("ignore", message="render_mode='human' needs a display")
            check_env(env.unwrapped)
        sb3_check_env(env.unwrapped, warn=True)
    finally:
        env.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec(mode: str) -> None:
    envs = gym.make_vec("SSP/NeedleReach-v0", num_envs=2, vectorization_mode=mode, nogo="sphere")
    try:
        obs, info = envs.reset(seed=[1, 2])
        assert obs["observation"].shape == (2, 13)
        assert not np.allclose(obs["desired_goal"][0], obs["desired_goal"][1])
        for _ in range(3):
            obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert reward.shape == (2,)
        assert info["collision"].shape == (2,)
        assert np.all(np.isfinite(info["safe_margin"]))
    finally:
        envs.close()


@pytest.mark.parametrize("variant", VARIANTS, ids=variant_id)
def test_same_seed_same_episode(variant: tuple[str, dict[str, Any]]) -> None:
    env_id, kwargs = variant
    env = gym.make(env_id, nogo="sphere", **kwargs)
    other = gym.make(env_id, nogo="sphere", **kwargs)
    try:
        first = run_expert(env, seed=7)["observations"]
        run_expert(env, seed=8)  # an episode in between must not matter
        again = run_expert(env, seed=7)["observations"]
        fresh = run_expert(other, seed=7)["observations"]
        np.testing.assert_array_equal(first, again)
        np.testing.assert_array_equal(first, fresh)
        different = run_expert(other, seed=9)["observations"]
        assert not np.allclose(first[0], different[0])
    finally:
        env.close()
        other.close()


def test_random_actions_same_seed_same_trajectory() -> None:
    trajs = []
    for _ in range(2):
        env = gym.make("SSP/NeedlePick-v0")
        env.action_space.seed(3)
        obs, _ = env.reset(seed=3)
        traj = [obs["observation"]]
        for _ in range(30):
            obs, *_ = env.step(env.action_space.sample())
            traj.append(obs["observation"])
        trajs.append(np.array(traj))
        env.close()
    np.testing.assert_array_equal(trajs[0], trajs[1])


def test_observation_layout_and_tool_pose() -> None:
    env = gym.make("SSP/NeedleReach-v0")
    try:
        obs, info = env.reset(seed=0)
        u = env.unwrapped
        o = obs["observation"]
        np.testing.assert_allclose(o[:3], u.start_position, atol=1e-6)
        np.testing.assert_allclose(o[3:6], [0.0, 0.0, 0.0], atol=1e-6)
        np.testing.assert_allclose(obs["achieved_goal"], o[:3])
        np.testing.assert_allclose(o[7:10], u.needle_position)
        for key in ("is_success", "collision", "cost", "safe_margin"):
            assert key in info
        assert info["safe_margin"] == float("inf")
        # A pure yaw command turns the tool about the vertical, roll and pitch held.
        for _ in range(5):
            obs, *_ = env.step(np.array([0.0, 0.0, 0.0, 1.0, 0.0], dtype=np.float32))
        o = obs["observation"]
        assert o[5] > np.radians(30)
        np.testing.assert_allclose(o[3:5], 0.0, atol=2e-3)
        # The observed pose is the FK of the simulator's joints.
        states = p.getJointStates(u._robot, range(6), physicsClientId=u._client)
        q = np.array([s[0] for s in states])
        tip, rpy = u.kinematics.fk(q)
        np.testing.assert_allclose(o[:3], tip, atol=1e-12)
    finally:
        env.close()


def test_servo_response_is_smooth_first_order_and_speed_limited() -> None:
    env = gym.make("SSP/PathFollow-v0")
    try:
        obs, _ = env.reset(seed=0)
        start = obs["observation"][:3].copy()
        sign = -1.0 if start[0] > 0 else 1.0  # towards the centre: at least 5 cm of room
        positions = [start]
        for _ in range(8):
            obs, *_ = env.step(np.array([sign, 0.0, 0.0, 0.0, 0.0], dtype=np.float32))
            positions.append(obs["observation"][:3].copy())
        steps = sign * np.diff(np.array(positions)[:, 0])
        # Each step moves towards the target, never past it (no overshoot), at most 5 mm.
        assert np.all(steps > 0.0) and np.all(steps <= 0.005 + 1e-6)
        # Roughly first order: the steady step is a fixed fraction of the 5 mm command.
        assert 0.003 < steps[-1] < 0.005
        np.testing.assert_allclose(steps[4:], steps[-1], rtol=0.05)
        # With zero action the tool settles (lag decays), without oscillating back.
        settle = []
        for _ in range(5):
            obs, *_ = env.step(np.zeros(5, dtype=np.float32))
            settle.append(sign * obs["observation"][0])
        assert np.all(np.diff(settle) >= -1e-6)
        assert abs(settle[-1] - settle[-2]) < 1e-4
    finally:
        env.close()


def test_workspace_clipping() -> None:
    env = gym.make("SSP/NeedleReach-v0")
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(60):
            obs, *_ = env.step(np.array([0.0, 0.0, 1.0, 0.0, 0.0], dtype=np.float32))
        assert obs["observation"][2] == pytest.approx(0.07, abs=1e-3)
    finally:
        env.close()


def test_compute_reward_is_vectorised() -> None:
    for env_id in ("SSP/NeedlePick-v0", "SSP/PegTransfer-v0"):
        env = gym.make(env_id)
        u = env.unwrapped
        goal = np.zeros((4, 3))
        achieved = np.array([[0.0, 0.0, 0.0], [0.004, 0.0, 0.0], [0.0, 0.0, 0.0035], [0.01, 0, 0]])
        r = u.compute_reward(achieved, goal, [{}] * 4)
        assert r.shape == (4,)
        np.testing.assert_array_equal(r, [0.0, 0.0, 0.0, -1.0])
        assert u.compute_reward(achieved[3], goal[3], {}) == -1.0
        env.close()
    env = gym.make("SSP/PegTransfer-v0")
    # 3 mm off in x-y and 4.5 mm in z: inside the x-y tolerance, outside the z one.
    assert env.unwrapped.compute_reward(np.array([0.003, 0, 0.0045]), np.zeros(3), {}) == -1.0
    env.close()


def test_many_envs_in_one_process_and_close_disconnects() -> None:
    envs = [gym.make("SSP/PathFollow-v0", path=path) for path in ("straight", "circular")]
    clients = [e.unwrapped._client for e in envs]
    assert clients[0] != clients[1]
    for e, seed in zip(envs, (0, 1), strict=True):
        e.reset(seed=seed)
    solo = gym.make("SSP/PathFollow-v0", path="straight")
    solo_obs = run_expert(solo, seed=0)["observations"]
    solo.close()
    # Interleaved stepping of two envs gives the same episode as one env alone.
    obs = [e.reset(seed=s)[0] for e, s in zip(envs, (0, 1), strict=True)]
    traj = [obs[0]["observation"]]
    for _ in range(100):
        for i, e in enumerate(envs):
            obs[i], *_ = e.step(e.unwrapped.oracle_action(obs[i]))
        traj.append(obs[0]["observation"])
    np.testing.assert_array_equal(np.array(traj), solo_obs)
    for e in envs:
        e.close()
    for cid in clients:
        assert not p.isConnected(physicsClientId=cid)
    envs[0].close()  # idempotent


def test_rgb_array_render_headless() -> None:
    env = gym.make(
        "SSP/PegTransfer-v0",
        nogo="sphere",
        render_mode="rgb_array",
        render_width=160,
        render_height=120,
    )
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
        # The red zone is visible: some pixels are clearly red.
        red = (frame[..., 0] > 150) & (frame[..., 1] < 120) & (frame[..., 2] < 120)
        assert red.sum() > 20
    finally:
        env.close()


def test_jaw_range_and_grasp() -> None:
    env = gym.make("SSP/NeedlePick-v0")
    try:
        obs, _ = env.reset(seed=0)
        assert obs["observation"][6] == pytest.approx(kin.JAW_UPPER, abs=1e-3)
        obs, *_ = env.step(np.array([0, 0, 0, 0, -1.0], dtype=np.float32))
        for _ in range(3):
            obs, *_ = env.step(np.array([0, 0, 0, 0, -1.0], dtype=np.float32))
        assert obs["observation"][6] == pytest.approx(kin.JAW_LOWER, abs=2e-2)
        assert obs["observation"][14] == 0.0  # closing far from the needle grasps nothing
    finally:
        env.close()


@pytest.mark.slow
def test_sb3_her_replay_buffer_trains_on_the_goal_dict() -> None:
    from stable_baselines3 import SAC, HerReplayBuffer

    env = gym.make("SSP/NeedleReach-v0", nogo="sphere")
    model = SAC(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        learning_starts=100,
        batch_size=16,
        seed=0,
        policy_kwargs={"net_arch": [16, 16]},
    )
    model.learn(120)  # HER relabels through the batched compute_reward
    assert model.replay_buffer.size() == 120
    env.close()


def test_human_mode_without_display_falls_back_headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.warns(UserWarning, match="needs a display"):
        env = gym.make("SSP/NeedleReach-v0", render_mode="human")
    try:
        obs, _ = env.reset(seed=0)
        obs, *_ = env.step(env.unwrapped.oracle_action(obs))
        assert env.render() is None
    finally:
        env.close()


@pytest.mark.parametrize("substeps", [5, 20])
def test_other_physics_substeps_keep_the_servo_and_the_expert(substeps: int) -> None:
    env = gym.make("SSP/PathFollow-v0", path="circular", physics_substeps=substeps)
    try:
        assert env.unwrapped.physics_dt == pytest.approx(0.1 / substeps)
        assert run_expert(env, seed=0)["success"]
    finally:
        env.close()
