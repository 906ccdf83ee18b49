"""gymnasium's and stable-baselines3's env checkers on the filtered env."""

from __future__ import annotations

import types
import warnings

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import ssp_gym  # noqa: F401  (registers the envs)
import ssp_gym.safety.filter as filter_module
from ssp_gym.wrappers import SafetyFilterWrapper


@pytest.fixture
def frozen_clock(monkeypatch):
    """``info["safety"]["solve_time"]`` is wall time, so two identical seeded steps differ in it
    and gymnasium's step-determinism check fails on that alone. Freeze the filter's clock to
    check everything else exactly."""
    monkeypatch.setattr(filter_module, "time", types.SimpleNamespace(perf_counter=lambda: 0.0))


def _wrapped() -> gym.Env:
    return SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder"))


def _no_warnings_but_known(caught) -> list[str]:
    known = ("is different from the unwrapped version", "needs a display")
    return [str(w.message) for w in caught if not any(k in str(w.message) for k in known)]


@pytest.mark.parametrize("make", [_wrapped, lambda: gym.make("SSP/SafeNeedlePick-v0",
                                                                nogo="cylinder")])
def test_gymnasium_check_env(frozen_clock, make):
    env = make()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
        assert not _no_warnings_but_known(caught)
    finally:
        env.close()


def test_solve_time_is_the_only_nondeterministic_info():
    """Without the frozen clock, two seeded identical steps differ only in the timing."""
    from gymnasium.utils.env_checker import data_equivalence

    env = _wrapped()
    try:
        action = env.action_space.sample()
        infos = []
        for _ in range(2):
            env.reset(seed=123)
            infos.append(env.step(action)[-1])
        differ = [k for k in infos[0]["safety"]
                  if not data_equivalence(infos[0]["safety"][k], infos[1]["safety"][k])]
        assert set(differ) <= {"solve_time"}
        rest = [k for k in infos[0] if k != "safety"
                and not data_equivalence(infos[0][k], infos[1][k])]
        assert not rest
    finally:
        env.close()


@pytest.mark.parametrize("make", [_wrapped, lambda: gym.make("SSP/SafeNeedlePick-v0",
                                                                nogo="cylinder")])
def test_sb3_check_env(frozen_clock, make):
    env = make()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sb3_check_env(env)  # a goal env: it also calls env.compute_reward on the wrapper
        assert not _no_warnings_but_known(caught)
    finally:
        env.close()
