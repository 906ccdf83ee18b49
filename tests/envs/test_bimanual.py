"""The two-arm tasks: spaces and layout, per-arm actions and workspaces, seeded determinism,
the experts' handovers, zones over both arms, the instrument margin on a constructed clash and
the handover exemption, the reward, the safety contract and bad input."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium_robotics.core import GoalEnv
from scipy.optimize import minimize

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.envs.bimanual import INSTRUMENT_RADII, RCM1, RCM2, WORKSPACE1, WORKSPACE2
from ssp_gym.safety import MultiArmSafetyEnv, SafetyEnv, YawLimitedEnv

TASKS = ["SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0"]


def expert_episode(env: gym.Env, seed: int) -> dict[str, Any]:
    obs, info = env.reset(seed=seed)
    observations, infos = [obs], [info]
    while True:
        obs, reward, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            break
    held = np.array([o["achieved_goal"][3:5] for o in observations]) > 0.5
    return {"obs": observations, "infos": infos, "held": held,
            "flat": np.array([o["observation"] for o in observations])}


@pytest.mark.parametrize("env_id", TASKS)
def test_spaces_layout_and_contract(env_id: str) -> None:
    env = gym.make(env_id)
    try:
        u = env.unwrapped
        assert isinstance(u, GoalEnv)
        assert isinstance(u, MultiArmSafetyEnv) and not isinstance(u, SafetyEnv)
        assert env.action_space.shape == (10,) and env.observation_space["observation"].shape \
            == (26,)
        assert env.observation_space["desired_goal"].shape == (5,)
        assert u.action_slices == (slice(0, 5), slice(5, 10))
        obs, info = env.reset(seed=3)
        o = obs["observation"]
        for i, robot in enumerate(a.robot for a in u.arms):
            q = np.array([s[0] for s in p.getJointStates(robot, range(6),
                                                         physicsClientId=u._client)])
            tip, rpy = u.arms[i].kinematics.fk(q)
            np.testing.assert_allclose(o[u.observation_slices[i]][:3], tip, atol=1e-12)
            np.testing.assert_allclose(o[u.observation_slices[i]][3:5], 0.0, atol=1e-6)
        np.testing.assert_array_equal(obs["achieved_goal"][:3], o[14:17])
        np.testing.assert_array_equal(obs["achieved_goal"][3:], o[24:26])
        np.testing.assert_array_equal(obs["desired_goal"][3:], u.desired_holders)
        for i in range(2):  # grasp vectors: the arm's grasp point minus its tip
            np.testing.assert_allclose(o[18 + 3 * i:21 + 3 * i] + o[7 * i:7 * i + 3],
                                       u._arm_grasp_point(i), atol=1e-12)
        for key in ("collision", "cost", "safe_margin", "tool_margin", "zone_collision", "clash",
                    "instrument_margin", "arm_tool_margins", "grasped", "handover_exempt"):
            assert key in info
        assert info["instrument_margin"] > 0 and info["safe_margin"] == np.inf
        # the contract: per-arm workspaces, geometry with each arm's RCM, instrument chains
        np.testing.assert_array_equal(u.arm_workspace(1)[1], WORKSPACE2[1])
        np.testing.assert_allclose(u.arm_tool_point_geometry(0)["pivot"][:2], RCM1[:2])
        np.testing.assert_allclose(u.arm_tool_point_offsets(1)[2], 0.0, atol=1e-8)
        chains = u.instrument_chains()
        np.testing.assert_array_equal(chains[:, 0], [RCM1, RCM2])
        np.testing.assert_array_equal(chains[:, 1:], u.tool_points()[:, :3])
        np.testing.assert_array_equal(u.instrument_geometry(0)["radii"], INSTRUMENT_RADII)
        with pytest.raises(AttributeError, match="arm_tool_point_offsets"):
            u.tool_point_offsets()
        with pytest.raises(ValueError, match="arm index"):
            u.arm_workspace(2)
        # no single-arm yaw clip: a YawLimitedEnv filter would keep psm1's yaw alone
        with pytest.raises(AttributeError, match="YAW_LIMIT"):
            u.yaw_limit  # noqa: B018
        assert not isinstance(u, YawLimitedEnv)
        # one route per arm (the handover's order is in reference_plan())
        assert u.reference_path().shape[0] == 2
        np.testing.assert_allclose(u.reference_path(0)[0], o[0:3], atol=1e-6)
        with pytest.raises(ValueError, match="arm index"):
            u.reference_path(2)
    finally:
        env.close()


def test_each_arm_reads_its_slice_and_stays_in_its_half() -> None:
    env = gym.make("SSP/BiPegTransfer-v0")
    try:
        obs, _ = env.reset(seed=0)
        start = obs["observation"].copy()
        a = np.zeros(10, dtype=np.float32)
        a[0] = 1.0  # psm1 +x only
        obs, *_ = env.step(a)
        moved = obs["observation"] - start
        assert 0.002 < moved[0] <= 0.005 + 1e-6  # same scaling as one arm: at most 5 mm a step
        assert np.all(np.abs(moved[7:10]) < 1e-4)  # psm2 still
        # psm1 driven to -y and psm2 to +y stop at their workspace halves' edges
        a = np.zeros(10, dtype=np.float32)
        a[1], a[6] = -1.0, 1.0
        a[2] = a[7] = -0.3
        for _ in range(25):
            obs, *_ = env.step(a)
        o = obs["observation"]
        assert o[1] == pytest.approx(WORKSPACE1[0][1], abs=1e-3)
        assert o[8] == pytest.approx(WORKSPACE2[1][1], abs=1e-3)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", TASKS)
def test_expert_succeeds_with_a_real_handover(env_id: str) -> None:
    env = gym.make(env_id)
    try:
        for seed in (0, 1, 2):
            ep = expert_episode(env, seed)
            assert ep["infos"][-1]["is_success"], f"seed {seed}"
            assert not any(i["collision"] for i in ep["infos"]), f"seed {seed}"
            held = ep["held"]
            both = np.flatnonzero(held[:, 0] & held[:, 1])
            assert both.size >= 1, "the two arms never held the object together"
            # psm1 lets go only at a step that starts and ends with psm2 holding
            released = np.flatnonzero(held[:-1, 0] & ~held[1:, 0])
            assert released.size >= 1
            for k in released:
                assert held[k, 1] and held[k + 1, 1]
            # from the first hold on, the object is never free until the end of the task
            first = int(np.flatnonzero(held.any(axis=1))[0])
            free = np.flatnonzero(~held[first:].any(axis=1))
            if free.size:
                assert all(ep["infos"][first + k]["is_success"] for k in free)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", TASKS)
def test_same_seed_same_episode(env_id: str) -> None:
    env, other = gym.make(env_id, nogo="sphere"), gym.make(env_id, nogo="sphere")
    try:
        first = expert_episode(env, 7)["flat"][:40]
        expert_episode(env, 8)
        np.testing.assert_array_equal(first, expert_episode(env, 7)["flat"][:40])
        np.testing.assert_array_equal(first, expert_episode(other, 7)["flat"][:40])
        assert not np.allclose(first[0], expert_episode(other, 9)["flat"][0])
    finally:
        env.close()
        other.close()


@pytest.mark.parametrize("nogo", ["sphere", "cylinder"])
@pytest.mark.parametrize("env_id", TASKS)
def test_bare_expert_hits_the_default_zone_on_the_handover_route(env_id: str, nogo: str) -> None:
    env = gym.make(env_id, nogo=nogo)
    try:
        ep = expert_episode(env, 4)
        infos = ep["infos"]
        hits = [i for i in infos[1:] if i["zone_collision"]]
        assert hits and all(i["collision"] and i["cost"] == 1.0 for i in hits)
        assert all(i["tool_margin"] < 0 for i in hits)
        assert ep["infos"][-1]["is_success"]  # zones are virtual: the expert still succeeds
        u = env.unwrapped
        start, end = u._zone_route()
        np.testing.assert_allclose(u.zone_specs()[0]["center"], 0.5 * (start + end))
        # every arm's checked points count: the per-arm margins agree with the overall one
        for i in infos[1:]:
            assert i["tool_margin"] == min(i["arm_tool_margins"])
    finally:
        env.close()


def _segment_distance_by_search(a0, a1, b0, b1) -> float:
    """Independent check: a grid over (s, t) refined by a bounded quasi-Newton search."""
    grid = np.linspace(0.0, 1.0, 41)
    s, t = np.meshgrid(grid, grid, indexing="ij")
    pts_a = a0 + s[..., None] * (a1 - a0)
    pts_b = b0 + t[..., None] * (b1 - b0)
    d = np.linalg.norm(pts_a - pts_b, axis=-1)
    k = np.unravel_index(np.argmin(d), d.shape)

    def fun(x: np.ndarray) -> float:
        return float(np.sum((a0 + x[0] * (a1 - a0) - b0 - x[1] * (b1 - b0)) ** 2))

    res = minimize(fun, [grid[k[0]], grid[k[1]]], bounds=[(0, 1), (0, 1)], method="L-BFGS-B",
                   options={"ftol": 1e-20, "gtol": 1e-14})
    return float(np.sqrt(min(res.fun, d.min() ** 2)))


def test_instrument_margin_on_a_constructed_clash() -> None:
    env = gym.make("SSP/BiPegTransfer-v0", instrument_clearance=0.003)
    try:
        obs, info = env.reset(seed=5)
        u = env.unwrapped
        meet = np.array([0.0, 0.0, 0.04])  # inside both arms' halves: drive both tips there
        clashed = False
        for _ in range(30):
            o = obs["observation"]
            a = np.concatenate((u._move_action(meet - o[0:3]), u._move_action(meet - o[7:10])))
            obs, _, _, _, info = env.step(a)
            chains = u.instrument_chains()
            want = min(_segment_distance_by_search(*chains[0, i:i + 2], *chains[1, j:j + 2])
                       - INSTRUMENT_RADII[i] - INSTRUMENT_RADII[j] - 0.003
                       for i in range(3) for j in range(3))
            assert u.instrument_margins().min() == pytest.approx(want, abs=1e-7)
            # the step's margin is the smallest over its substeps, the end state among them
            assert info["instrument_margin"] <= want + 1e-7
            assert info["clash"] == (info["instrument_margin"] < 0)
            assert not info["zone_collision"]
            assert info["collision"] == info["clash"] and info["cost"] == float(info["clash"])
            clashed |= info["clash"]
        assert clashed and info["instrument_margin"] < -0.005
    finally:
        env.close()


def test_handover_exempts_only_the_distal_pairs() -> None:
    env = gym.make("SSP/NeedleRegrasp-v0")
    try:
        obs, _ = env.reset(seed=0)
        u = env.unwrapped
        assert not u.instrument_exempt().any()
        while not (obs["achieved_goal"][3] > 0.5 and obs["achieved_goal"][4] > 0.5):
            obs, _, _, _, info = env.step(u.oracle_action(obs))
            assert not info["handover_exempt"]
        exempt = u.instrument_exempt()
        assert exempt.sum() == 4 and not exempt[0].any() and not exempt[:, 0].any()
        margins = u.instrument_margins()
        assert np.all(np.isinf(margins[exempt])) and np.all(np.isfinite(margins[~exempt]))
        obs, _, _, _, info = env.step(u.oracle_action(obs))  # psm1 lets go in this step
        assert info["handover_exempt"] and list(info["grasped"]) == [False, True]
    finally:
        env.close()


def test_letting_go_alone_drops_the_needle_and_a_slipping_second_hold_is_lost() -> None:
    env = gym.make("SSP/NeedleRegrasp-v0")
    try:
        obs, _ = env.reset(seed=1)
        z0 = obs["observation"][16]
        a = np.zeros(10, dtype=np.float32)
        a[4], a[9] = 1.0, 1.0  # psm1 opens, nobody else holds
        for _ in range(3):
            obs, _, _, _, info = env.step(a)
        assert list(info["grasped"]) == [False, False] and obs["observation"][16] < z0 - 0.005
        # the second holder that moves off its grasp point loses its hold; the carrier keeps it
        obs, _ = env.reset(seed=1)
        u = env.unwrapped
        while not obs["achieved_goal"][4] > 0.5:
            a = u.oracle_action(obs)
            a[4] = -1.0  # psm1 keeps holding
            obs, *_ = env.step(a)
        pull = np.zeros(10, dtype=np.float32)
        pull[4], pull[9] = -1.0, -1.0
        pull[6] = -1.0  # psm2 pulls away in -y with closed jaws
        for _ in range(3):
            obs, _, _, _, info = env.step(pull)
        assert list(info["grasped"]) == [True, False]
    finally:
        env.close()


@pytest.mark.parametrize("env_id", TASKS)
def test_reward_is_vectorised_and_needs_the_holders(env_id: str) -> None:
    env = gym.make(env_id)
    try:
        u = env.unwrapped
        ep = expert_episode(env, 0)
        ag = np.stack([o["achieved_goal"] for o in ep["obs"][1:]])
        dg = np.stack([o["desired_goal"] for o in ep["obs"][1:]])
        infos = np.array(ep["infos"][1:], dtype=object)
        rewards = u.compute_reward(ag, dg, infos)
        np.testing.assert_array_equal(rewards, [u.compute_reward(a, d, i)
                                                for a, d, i in zip(ag, dg, infos, strict=True)])
        np.testing.assert_array_equal(rewards == 0.0, [i["is_success"] for i in infos])
        assert rewards[-1] == 0.0 and rewards[0] == -1.0
        wrong = ag[-1].copy()
        wrong[3:] = 1.0 - dg[-1][3:]  # at the goal, held by the wrong arms
        assert u.compute_reward(wrong, dg[-1], {}) == -1.0
    finally:
        env.close()


def test_bad_input_is_refused() -> None:
    env = gym.make("SSP/NeedleRegrasp-v0")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"shape \(10,\)"):
            env.step(np.zeros(5))
        with pytest.raises(ValueError, match="finite"):
            env.step(np.full(10, np.nan))
    finally:
        env.close()
    with pytest.raises(ValueError, match="instrument_clearance"):
        gym.make("SSP/BiPegTransfer-v0", instrument_clearance=-0.001)
    with pytest.raises(TypeError, match="instrument_clearance"):
        gym.make("SSP/BiPegTransfer-v0", instrument_clearance="3mm")


def test_set_nogo_mid_episode_places_the_default_zone_on_the_route() -> None:
    env = gym.make("SSP/BiPegTransfer-v0")
    try:
        env.reset(seed=2)
        u = env.unwrapped
        version = u.zones_version
        u.set_nogo("cylinder")
        assert u.zones_version > version and u.zone_specs()[0]["type"] == "cylinder"
        start, end = u._zone_route()
        np.testing.assert_allclose(u.zone_specs()[0]["center"], 0.5 * (start + end))
    finally:
        env.close()


def test_every_nogo_form_and_vector_envs() -> None:
    corner = {"type": "sphere", "center": [0.045, -0.045, 0.004], "radius": 0.003}
    env = gym.make("SSP/NeedleRegrasp-v0", nogo=["cylinder", corner])
    try:
        env.reset(seed=0)
        specs = env.unwrapped.zone_specs()
        still = {"velocity": [0.0, 0.0, 0.0]}  # every reported spec has its velocity
        assert [z["type"] for z in specs] == ["cylinder", "sphere"]
        assert specs[1] == {**corner, **still}
    finally:
        env.close()
    envs = gym.make_vec("SSP/BiPegTransfer-v0", num_envs=2, vectorization_mode="sync",
                        nogo=corner)
    try:
        envs.reset(seed=[1, 2])
        obs, reward, _, _, info = envs.step(envs.action_space.sample())
        assert obs["observation"].shape == (2, 26) and reward.shape == (2,)
        assert info["grasped"].shape == (2, 2) and info["instrument_margin"].shape == (2,)
    finally:
        envs.close()


@pytest.mark.parametrize("env_id", TASKS)
def test_published_geometry_gives_a_sound_instrument_barrier(env_id: str) -> None:
    """The safety layer's tip-only instrument model, built from what the env publishes, never
    states a larger margin than the env's exact one (so its barrier >= 0 implies no clash), up
    to the servo's roll and pitch error (the model holds them at zero; the servo keeps them
    within about 1 mrad, 10 um at the wrist)."""
    from ssp_gym.safety.capsules import RCMInstrument, instrument_margins

    env = gym.make(env_id)
    try:
        u = env.unwrapped
        models = []
        for arm in range(u.n_arms):
            geo = u.instrument_geometry(arm)
            pitch, yaw, _ = geo["points"]
            models.append(RCMInstrument.from_geometry(
                geo["rcm"], u.arm_tool_point_geometry(arm), geo["radii"], pitch, yaw))
        obs, _ = env.reset(seed=6)
        for _ in range(60):
            tips = [obs["observation"][sl][:3] for sl in u.observation_slices]
            model = instrument_margins(models[0], tips[0], models[1], tips[1],
                                       u.instrument_clearance, u.instrument_exempt()).values
            exact = u.instrument_margins()
            assert np.all(model <= exact + 1e-5)
            assert np.all(np.isinf(model) == np.isinf(exact))
            obs, *_ = env.step(u.oracle_action(obs))
    finally:
        env.close()
