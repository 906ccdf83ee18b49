"""One-line construction: the registered safe variants, the keywords, and spec round trips."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the envs and their safe variants)
from ssp_gym.wrappers import SafetyFilterWrapper, UncertaintyMonitorWrapper
from ssp_gym.wrappers.registration import SAFE_ENV_IDS, make_safe_env, safe_id


def _chain(env: gym.Env) -> list[str]:
    """Wrapper class names from the outside in, down to the task class."""
    names = []
    while isinstance(env, gym.Wrapper):
        names.append(type(env).__name__)
        env = env.env
    return names + [type(env).__name__]


def _filtered_actions(env: gym.Env, seed: int, steps: int = 15) -> np.ndarray:
    """Applied actions under a nominal that drives at the zone (so the filter acts)."""
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        d = env.unwrapped.zones[0].center - obs["observation"][:3]
        act = np.zeros(5)
        act[:3] = d / (np.abs(d).max() + 1e-12)
        obs, _, term, trunc, info = env.step(act)
        out.append(info["safety"]["action"])
        if term or trunc:
            break
    return np.array(out)


def test_every_task_has_a_registered_safe_variant():
    for safe, task in SAFE_ENV_IDS.items():
        assert safe in gym.registry and task in gym.registry
        assert safe_id(task) == safe
    with pytest.raises(ValueError, match="no safe variant"):
        safe_id("CartPole-v1")


def test_safe_variant_is_the_filtered_task():
    env = gym.make("SSP/SafeNeedlePick-v0", nogo="cylinder")
    try:
        assert isinstance(env, SafetyFilterWrapper)
        assert _chain(env)[-1] == "NeedlePickEnv"
        assert "TimeLimit" in _chain(env)  # the task's own gym.make adds its time limit
        assert env.unwrapped.spec.id == "SSP/SafeNeedlePick-v0"
        assert env.unwrapped.spec.kwargs["nogo"] == "cylinder"
        # the spec is "the task + the recorded wrappers" (see the registration module)
        assert env.spec.id == "SSP/NeedlePick-v0"
        assert [w.name for w in env.spec.additional_wrappers] == ["SafetyFilterWrapper"]
        env.reset(seed=0)
        _, _, _, _, info = env.step(env.action_space.sample())
        assert "safety" in info and info["safety"]["action"].shape == (5,)
    finally:
        env.close()


def test_keywords_reach_the_wrappers():
    env = gym.make(
        "SSP/SafeNeedleReach-v0", nogo="sphere",
        safety_kwargs={"gamma": 8.0, "margin": 0.002}, monitor_kwargs={"inflation": 1.5},
    )
    try:
        assert env.gamma == 8.0 and env.margin == 0.002
        assert isinstance(env.env, UncertaintyMonitorWrapper) and env.env.inflation == 1.5
        assert env.monitor is env.env  # the filter uses the monitored bounds
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.zeros(5))
        assert "safety" in info and "uncertainty" in info
        names = [w.name for w in env.spec.additional_wrappers]
        assert names == ["UncertaintyMonitorWrapper", "SafetyFilterWrapper"]
        assert env.spec.additional_wrappers[-1].kwargs["gamma"] == 8.0
    finally:
        env.close()


def test_safety_false_gives_the_bare_task():
    env = gym.make("SSP/SafeNeedleReach-v0", nogo="sphere", safety=False)
    try:
        assert "SafetyFilterWrapper" not in _chain(env)
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.zeros(5))
        assert "safety" not in info
    finally:
        env.close()


def test_bad_keywords():
    with pytest.raises(TypeError, match="safety_kwargs must be a dict"):
        gym.make("SSP/SafeNeedleReach-v0", nogo="sphere", safety_kwargs=3)
    with pytest.raises(TypeError):
        gym.make("SSP/SafeNeedleReach-v0", nogo="sphere", safety_kwargs={"gama": 1.0})
    with pytest.raises(ValueError, match="unknown task"):
        make_safe_env("SSP/NoSuchTask-v0")
    with pytest.raises(ValueError, match="margin"):
        gym.make("SSP/SafeNeedleReach-v0", nogo="sphere", safety_kwargs={"margin": -1.0})


def test_safe_ids_work_without_zones():
    """``SSP/Safe*`` without ``nogo=``: the workspace walls are filtered."""
    env = gym.make("SSP/SafeNeedlePick-v0")
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["safety"]["status"] == "ok"
    assert len(info["safety"]["barrier_values"]) == 6
    env.close()


@pytest.mark.parametrize("how", ["manual", "registered"])
def test_spec_rebuilds_the_same_stack_and_actions(how):
    if how == "manual":
        env = SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder"), gamma=8.0,
                                  margin=0.002)
    else:
        env = gym.make("SSP/SafeNeedlePick-v0", nogo="cylinder",
                       safety_kwargs={"gamma": 8.0, "margin": 0.002})
    rebuilt = gym.make(env.spec)
    try:
        assert rebuilt.spec == env.spec
        assert _chain(rebuilt) == [n for n in _chain(env)]
        wrapper = env.spec.additional_wrappers[-1]
        assert wrapper.name == "SafetyFilterWrapper"
        assert wrapper.entry_point == "ssp_gym.wrappers.layer:SafetyFilterWrapper"
        assert wrapper.kwargs["gamma"] == 8.0 and wrapper.kwargs["margin"] == 0.002
        assert rebuilt.gamma == 8.0 and rebuilt.margin == 0.002
        a = _filtered_actions(env, seed=4)
        b = _filtered_actions(rebuilt, seed=4)
        assert a.shape == b.shape and len(a) > 5
        np.testing.assert_allclose(a, b, atol=1e-12)
    finally:
        env.close()
        rebuilt.close()
