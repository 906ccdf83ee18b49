"""Under a safety filter the replay buffer keeps the nominal action, or the applied one."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.policies import Demonstrations, make_sb3


def test_buffer_stores_applied_action(reach_demos: Demonstrations) -> None:
    env = gym.make("SSP/NeedleReach-v0")
    for algo in ("dex", "td3"):
        model = make_sb3(algo, env, reach_demos.subset(1), net_arch=(8,), learning_starts=100,
                         store_action="applied")
        model.learn(1)  # sets the last observation
        before = model.replay_buffer.pos
        obs = model._last_obs
        nominal = np.ones((1, 5), dtype=np.float32)
        applied = np.array([0.1, -0.2, 0.3, 0.0, 0.0], dtype=np.float32)
        info = {"safety": {"action": applied, "nominal_action": nominal[0]}}
        model._store_transition(model.replay_buffer, nominal, obs, np.zeros(1),
                                np.array([False]), [info])
        np.testing.assert_allclose(model.replay_buffer.actions[before, 0], applied)
        # Without a filter the agent's action is kept.
        model._store_transition(model.replay_buffer, nominal, obs, np.zeros(1),
                                np.array([False]), [{}])
        np.testing.assert_allclose(model.replay_buffer.actions[before + 1, 0], nominal[0])


def test_store_action_nominal_keeps_the_agents_action(reach_demos: Demonstrations) -> None:
    """The default: the filter is part of the environment, the agent's action is stored."""
    env = gym.make("SSP/NeedleReach-v0")
    applied = np.array([0.1, -0.2, 0.3, 0.0, 0.0], dtype=np.float32)
    nominal = np.ones((1, 5), dtype=np.float32)
    for algo in ("dex", "sac"):
        model = make_sb3(algo, env, reach_demos.subset(1), net_arch=(8,), learning_starts=100)
        assert model.store_action == "nominal"
        model.learn(1)
        before = model.replay_buffer.pos
        info = {"safety": {"action": applied, "nominal_action": nominal[0]}}
        model._store_transition(model.replay_buffer, nominal, model._last_obs, np.zeros(1),
                                np.array([False]), [info])
        np.testing.assert_allclose(model.replay_buffer.actions[before, 0], nominal[0])


def test_store_action_is_checked(reach_demos: Demonstrations) -> None:
    env = gym.make("SSP/NeedleReach-v0")
    with pytest.raises(ValueError, match="store_action must be"):
        make_sb3("td3", env, reach_demos.subset(1), net_arch=(8,), store_action="filtered")
    with pytest.raises(ValueError, match="off-policy"):
        make_sb3("ppo", env, reach_demos.subset(1), net_arch=(8,), store_action="nominal")
