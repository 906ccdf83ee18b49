"""gymnasium's and stable-baselines3's env checkers on every filtered id and wrapper stack."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.wrappers import (
    SafetyFilterWrapper,
    TaskSpaceWrapper,
    UncertaintyMonitorWrapper,
)
from ssp_gym.wrappers.registration import SAFE_ENV_IDS

STACKS = {
    "filter": lambda: SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder")),
    "monitor+filter": lambda: SafetyFilterWrapper(UncertaintyMonitorWrapper(
        gym.make("SSP/NeedleReach-v0", nogo="sphere"))),
    "task_space+filter": lambda: SafetyFilterWrapper(TaskSpaceWrapper(
        gym.make("SSP/NeedleReach-v0", nogo="sphere"))),
}


def _unexpected(caught) -> list[str]:
    known = ("is different from the unwrapped version", "needs a display")
    return [str(w.message) for w in caught if not any(k in str(w.message) for k in known)]


@pytest.mark.parametrize("env_id", sorted(SAFE_ENV_IDS))
@pytest.mark.parametrize("nogo", [None, "cylinder"])
def test_gymnasium_check_env_on_every_safe_id(env_id: str, nogo) -> None:
    env = gym.make(env_id, nogo=nogo)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
        assert not _unexpected(caught)
    finally:
        env.close()


@pytest.mark.parametrize("stack", sorted(STACKS))
def test_gymnasium_and_sb3_check_env_on_wrapper_stacks(stack: str) -> None:
    env = STACKS[stack]()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
            sb3_check_env(env)  # a goal env: it also calls env.compute_reward on the wrapper
        assert not _unexpected(caught)
    finally:
        env.close()


def test_timing_only_on_request_and_the_only_nondeterministic_entry() -> None:
    env = SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder"),
                              record_timing=True)
    try:
        action = env.action_space.sample()
        infos = []
        for _ in range(2):
            env.reset(seed=123)
            infos.append(env.step(action)[-1])
        assert infos[0]["safety"]["solve_time"] > 0
        differ = [k for k in infos[0]["safety"]
                  if not data_equivalence(infos[0]["safety"][k], infos[1]["safety"][k])]
        assert set(differ) <= {"solve_time"}
    finally:
        env.close()
    plain = SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder"))
    plain.reset(seed=0)
    *_, info = plain.step(np.zeros(5))
    assert "solve_time" not in info["safety"]
    plain.close()
