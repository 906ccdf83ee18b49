"""SB3 on Gymnasium vector envs (the batched filter included) and replay buffers that store the
applied action by default."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.wrappers import (
    SafeHerReplayBuffer,
    SafeReplayBuffer,
    SB3VecEnv,
    VectorSafetyFilter,
)
from ssp_gym.wrappers.sb3 import SafeDictReplayBuffer, to_policy_scale
from ssp_gym.wrappers.sb3_vec import split_vector_info

ENV = "SSP/NeedleReach-v0"


@pytest.fixture(autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _filtered(n: int, mode: AutoresetMode) -> SB3VecEnv:
    return SB3VecEnv(VectorSafetyFilter(gym.make_vec(
        ENV, num_envs=n, vectorization_mode="sync", nogo="sphere",
        vector_kwargs={"autoreset_mode": mode})))


def test_split_vector_info_follows_masks_and_nesting() -> None:
    info = {
        "is_success": np.array([True, False, True]), "_is_success": np.array([1, 1, 0], bool),
        "safety": {"action": np.arange(6.0).reshape(3, 2),
                   "status": np.array(["ok", "relaxed", "ok"])},
        "episode": {"r": np.array([0.0, -3.0, 0.0]), "_r": np.array([False, True, False])},
        "_episode": np.array([False, True, False]),
        "total": 7,
    }
    out = split_vector_info(info, 3)
    assert out[0]["is_success"] and "is_success" not in out[2]
    np.testing.assert_array_equal(out[1]["safety"]["action"], [2.0, 3.0])
    assert [o["safety"]["status"] for o in out] == ["ok", "relaxed", "ok"]
    assert out[1]["episode"] == {"r": -3.0} and "episode" not in out[0]
    assert all(o["total"] == 7 for o in out)


def test_refuses_what_it_cannot_adapt() -> None:
    with pytest.raises(TypeError, match="gymnasium.vector.VectorEnv"):
        SB3VecEnv(gym.make(ENV))  # type: ignore[arg-type]
    # (every autoreset mode is adapted: tests/wrappers/test_sb3_vec_autoreset.py)


def _episode_rollout(mode: AutoresetMode, steps: int) -> list[tuple[Any, ...]]:
    env = _filtered(2, mode)
    env.seed(3)
    obs = env.reset()
    rng = np.random.default_rng(0)
    out = [(obs, None, None, None)]
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (2, 5)).astype(np.float32)
        obs, reward, done, infos = env.step(actions)
        out.append((obs, reward, done, infos))
    env.close()
    return out


def test_autoreset_same_step_and_disabled_agree_and_give_terminal_observations() -> None:
    steps = 103  # one episode end (the 100-step time limit) and a few steps after
    same = _episode_rollout(AutoresetMode.SAME_STEP, steps)
    disabled = _episode_rollout(AutoresetMode.DISABLED, steps)
    for (o1, r1, d1, i1), (o2, r2, d2, i2) in zip(same, disabled, strict=True):
        for k in o1:
            np.testing.assert_allclose(o1[k], o2[k], atol=1e-12)
        if r1 is None:
            continue
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(d1, d2)
        for a, b in zip(i1, i2, strict=True):
            np.testing.assert_allclose(a["safety"]["action"], b["safety"]["action"])
            assert ("terminal_observation" in a) == ("terminal_observation" in b)
    obs_before, _, _, _ = same[100 - 1]
    _, _, done, infos = same[100]
    assert done.all()  # both sub-envs reached the time limit at step 100
    for i in range(2):
        info = infos[i]
        assert info["TimeLimit.truncated"] is True
        term = info["terminal_observation"]
        assert set(term) == {"observation", "achieved_goal", "desired_goal"}
        # the terminal observation is the last one of the episode, the returned one the new
        # episode's first (a new goal)
        assert not np.allclose(term["desired_goal"], same[100][0]["desired_goal"][i])
        np.testing.assert_allclose(term["desired_goal"], obs_before["desired_goal"][i])
        assert info["safety"]["status"] in ("ok", "relaxed", "fallback", "violated")
        assert "is_success" in info and "collision" in info  # the last step's info


def test_env_method_get_attr_set_attr_with_indices() -> None:
    env = _filtered(3, AutoresetMode.SAME_STEP)
    try:
        obs = env.reset()
        ag, dg = obs["achieved_goal"][1:2], obs["desired_goal"][1:2]
        (reward,) = env.env_method("compute_reward", ag, dg, [{}], indices=[1])
        np.testing.assert_array_equal(reward, [-1.0])
        (same,) = env.env_method("compute_reward", dg, dg, [{}], indices=1)
        np.testing.assert_array_equal(same, [0.0])
        assert env.get_attr("distance_threshold") == [0.005] * 3
        env.set_attr("max_position_step", 0.004, indices=[1])
        assert env.get_attr("max_position_step") == [0.005, 0.004, 0.005]
        env.set_attr("max_position_step", 0.003)
        assert env.get_attr("max_position_step", indices=[0, 2]) == [0.003, 0.003]
        assert env.env_is_wrapped(gym.wrappers.TimeLimit) == [True] * 3
    finally:
        env.close()


def _dict_space() -> spaces.Dict:
    box = {"observation": 4, "achieved_goal": 3, "desired_goal": 3}
    return spaces.Dict({k: spaces.Box(-10, 10, (n,), dtype=np.float64) for k, n in box.items()})


def _obs(n_envs: int) -> dict[str, np.ndarray]:
    return {k: np.zeros((n_envs, s.shape[0])) for k, s in _dict_space().spaces.items()}


@pytest.mark.parametrize("store", ["applied", "nominal"])
def test_safe_replay_buffer_stores_the_nominal_action_by_default(store: str) -> None:
    action_space = spaces.Box(-2.0, 2.0, (2,), dtype=np.float32)
    kwargs = {} if store == "nominal" else {"store": "applied"}
    buf = SafeReplayBuffer(8, _dict_space(), action_space, n_envs=2, **kwargs)
    assert isinstance(buf, SafeDictReplayBuffer) and isinstance(buf, SafeReplayBuffer)
    nominal = np.array([[0.5, 0.5], [-0.5, 1.0]])  # policy scale
    applied = np.array([[1.0, -2.0], [-1.0, 2.0]])  # env scale, box [-2, 2]
    infos = [{"safety": {"action": applied[i], "nominal_action": 2 * nominal[i],
                         "intervened": i == 0, "status": "ok"}} for i in range(2)]
    buf.add(_obs(2), _obs(2), nominal, np.zeros(2), np.zeros(2), infos)
    expected = to_policy_scale(applied, -2.0, 2.0) if store == "applied" else nominal
    np.testing.assert_allclose(buf.actions[0], expected)
    assert buf.store == store and buf.n_corrected == 1


def test_safe_replay_buffer_box_observations_and_refusals() -> None:
    box_obs = spaces.Box(-1, 1, (3,))
    buf = SafeReplayBuffer(4, box_obs, spaces.Box(-1, 1, (2,)), store="applied")
    assert type(buf) is SafeReplayBuffer
    with pytest.raises(KeyError, match="needs info\\['safety'\\]"):
        buf.add(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)), np.zeros(1),
                np.zeros(1), [{}])
    with pytest.raises(ValueError, match="store must be one of"):
        SafeReplayBuffer(4, box_obs, spaces.Box(-1, 1, (2,)), store="both")
    with pytest.raises(ValueError, match="Box action space"):
        SafeReplayBuffer(4, box_obs, spaces.Discrete(3))


@pytest.mark.slow
def test_sb3_trains_on_the_batched_filter_ppo_and_sac_her() -> None:
    from stable_baselines3 import PPO, SAC

    env = _filtered(2, AutoresetMode.SAME_STEP)
    try:
        ppo = PPO("MultiInputPolicy", env, n_steps=16, batch_size=16, n_epochs=1, seed=0,
                  policy_kwargs={"net_arch": [16]})
        ppo.learn(32)
        assert ppo.num_timesteps == 32
        sac = SAC("MultiInputPolicy", env, learning_starts=202, buffer_size=500,
                  batch_size=16, seed=0, policy_kwargs={"net_arch": [16]},
                  replay_buffer_class=SafeHerReplayBuffer,
                  replay_buffer_kwargs={"n_sampled_goal": 2,
                                        "goal_selection_strategy": "future"})
        sac.learn(210)  # past one episode end, so HER relabels through env_method
        rb = sac.replay_buffer
        assert rb.store == "nominal" and rb.pos == 105  # 210 steps of 2 sub-envs
    finally:
        env.close()
