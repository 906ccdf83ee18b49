"""SB3 agents train on the filtered env: the replay buffer's action choice, HER, the logger."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.noise import NormalActionNoise

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.wrappers import SafetyFilterWrapper
from ssp_gym.wrappers.sb3 import SafeHerReplayBuffer, SafetyLoggerCallback

HER = {"n_sampled_goal": 4, "goal_selection_strategy": "future"}


def _small() -> dict:
    """Small nets; a fresh dict each time (SB3 algorithms add their own keys to it)."""
    return {"net_arch": [32, 32]}


LOGGED = ["intervention_rate", "mean_correction", "max_correction", "min_safe_margin",
          "min_barrier", "collisions", "interventions", "solve_time_ms", "ep_interventions",
          "ep_mean_correction", "ep_max_correction", "ep_min_barrier", "ep_collisions"]


@pytest.fixture(autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # small nets: threads only add overhead on a shared machine
    yield
    torch.set_num_threads(before)


class _Recorder(BaseCallback):
    """Per step: the buffer slot the transition goes to, applied, nominal and SB3's action."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []

    def _on_step(self) -> bool:
        safety = self.locals["infos"][0]["safety"]
        self.rows.append((
            int(self.model.replay_buffer.pos), np.array(safety["action"]),
            np.array(safety["nominal_action"]), np.array(self.locals["buffer_actions"][0]),
        ))
        return True


def _filtered(max_episode_steps: int | None = None) -> gym.Env:
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    return SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere", **kwargs))


def _stored(buffer: SafeHerReplayBuffer, rows) -> tuple[np.ndarray, ...]:
    pos = np.array([r[0] for r in rows])
    return (buffer.actions[pos, 0], np.array([r[1] for r in rows]),
            np.array([r[2] for r in rows]), np.array([r[3] for r in rows]))


def _scalar_tags(log_dir: Path) -> set[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags: set[str] = set()
    for events in log_dir.rglob("events.out.tfevents.*"):
        acc = EventAccumulator(str(events))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
    return tags


def test_sac_her_2000_steps_stores_applied_actions_and_logs(tmp_path):
    env = _filtered()
    model = SAC(
        "MultiInputPolicy", env, learning_starts=200, buffer_size=2500, batch_size=64, seed=0,
        policy_kwargs=_small(), replay_buffer_class=SafeHerReplayBuffer,
        replay_buffer_kwargs={**HER, "store": "applied"}, tensorboard_log=str(tmp_path),
    )
    recorder = _Recorder()
    model.learn(2000, callback=CallbackList([recorder, SafetyLoggerCallback()]))
    buffer = model.replay_buffer
    assert isinstance(buffer, SafeHerReplayBuffer) and buffer.store == "applied"
    stored, applied, nominal, _ = _stored(buffer, recorder.rows)
    assert len(recorder.rows) == 2000
    corrected = np.abs(applied - nominal).max(axis=1) > 1e-6
    assert corrected.sum() > 20, "the run must see the filter act for the test to mean much"
    assert buffer.n_corrected >= corrected.sum()
    np.testing.assert_allclose(stored, applied, atol=1e-6)  # float32 storage
    assert np.abs(stored[corrected] - nominal[corrected]).max() > 1e-3

    # HER: relabelled goals (achieved goals, not episode goals) with rewards recomputed for them
    batch = buffer.sample(512)
    desired = batch.observations["desired_goal"].numpy()
    achieved_next = batch.next_observations["achieved_goal"].numpy()
    rewards = env.unwrapped.compute_reward(achieved_next, desired, None)
    np.testing.assert_allclose(batch.rewards.numpy()[:, 0], rewards, atol=1e-6)
    episode_goals = np.unique(buffer.observations["desired_goal"][: buffer.pos, 0], axis=0)
    relabelled = ~np.any(
        np.all(np.isclose(desired[:, None, :], episode_goals[None], atol=1e-7), axis=2), axis=1
    )
    assert 0.5 < relabelled.mean() < 1.0  # n_sampled_goal=4: about 4/5 virtual
    sampled = batch.actions.numpy()
    assert np.all(np.isclose(sampled[:, None, :], stored[None], atol=1e-6).all(axis=2).any(1))

    tags = _scalar_tags(tmp_path)
    missing = [k for k in LOGGED if f"safety/{k}" not in tags]
    assert not missing, f"not logged: {missing} (logged: {sorted(tags)})"


def test_sac_her_stores_nominal_actions_on_request():
    model = SAC(
        "MultiInputPolicy", _filtered(max_episode_steps=50), learning_starts=100,
        buffer_size=500, batch_size=32, seed=1, policy_kwargs=_small(),
        replay_buffer_class=SafeHerReplayBuffer, replay_buffer_kwargs={**HER, "store": "nominal"},
    )
    recorder = _Recorder()
    model.learn(300, callback=recorder)
    stored, applied, nominal, policy = _stored(model.replay_buffer, recorder.rows)
    np.testing.assert_allclose(stored, policy, atol=1e-6)
    np.testing.assert_allclose(stored, nominal, atol=1e-6)  # Box(-1, 1): same scale
    corrected = np.abs(applied - nominal).max(axis=1) > 1e-6
    assert corrected.any()
    assert np.abs(stored[corrected] - applied[corrected]).max() > 1e-3


@pytest.mark.parametrize("algo", [TD3, DDPG])
def test_td3_ddpg_with_her_train_under_the_filter(algo):
    env = _filtered(max_episode_steps=50)
    model = algo(
        "MultiInputPolicy", env, learning_starts=100, buffer_size=500, batch_size=32, seed=2,
        policy_kwargs=_small(), action_noise=NormalActionNoise(np.zeros(5), 0.3 * np.ones(5)),
        replay_buffer_class=SafeHerReplayBuffer, replay_buffer_kwargs=HER,
    )
    recorder = _Recorder()
    model.learn(300, callback=CallbackList([recorder, SafetyLoggerCallback()]))
    stored, _, nominal, _ = _stored(model.replay_buffer, recorder.rows)
    assert model.replay_buffer.store == "nominal"  # the default, as DEX's and SB3's buffers
    np.testing.assert_allclose(stored, nominal, atol=1e-6)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert action.shape == (5,) and np.all(np.abs(action) <= 1.0)


def test_applied_store_needs_a_filtered_env():
    env = gym.make("SSP/NeedleReach-v0", nogo="sphere", max_episode_steps=20)
    model = SAC("MultiInputPolicy", env, learning_starts=30, buffer_size=100,
                policy_kwargs=_small(), replay_buffer_class=SafeHerReplayBuffer,
                replay_buffer_kwargs={**HER, "store": "applied"})
    with pytest.raises(KeyError, match="info\\['safety'\\]"):
        model.learn(5)
    with pytest.raises(ValueError, match="store must be one of"):
        SAC("MultiInputPolicy", env, policy_kwargs=_small(),
            replay_buffer_class=SafeHerReplayBuffer, replay_buffer_kwargs={**HER, "store": "both"})


def test_policy_scale_of_an_asymmetric_box():
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = DummyVecEnv([lambda: _filtered(max_episode_steps=20)])
    box = gym.spaces.Box(0.0, 2.0, (5,))
    buffer = SafeHerReplayBuffer(50, vec.observation_space, box, env=vec, **HER)
    np.testing.assert_allclose(buffer.to_policy_scale(np.array([0.0, 1.0, 2.0, 0.5, 1.5])),
                               [-1.0, 0.0, 1.0, -0.5, 0.5])
    vec.close()


def test_plain_her_buffer_trains_on_the_filtered_env_unchanged():
    from stable_baselines3 import HerReplayBuffer

    model = SAC(
        "MultiInputPolicy", _filtered(max_episode_steps=50), learning_starts=100,
        buffer_size=300, batch_size=32, seed=3, policy_kwargs=_small(),
        replay_buffer_class=HerReplayBuffer, replay_buffer_kwargs=HER,
    )
    model.learn(150, callback=SafetyLoggerCallback())
    assert model.num_timesteps == 150
