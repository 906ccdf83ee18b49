"""The default safety stack on the PSM tasks with the shipped models: ground-truth collisions are
counted by the env at every physics substep over all checked tool points."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.wrappers import SafetyFilterWrapper

TASKS = ["SSP/NeedleReach-v0", "SSP/NeedlePick-v0", "SSP/GauzeRetrieve-v0", "SSP/PegTransfer-v0"]


def adversary(obs: dict, zone) -> np.ndarray:
    """Full speed straight at the zone centre."""
    d = zone.center - obs["observation"][:3]
    a = np.zeros(5)
    a[:3] = d / np.abs(d).max()
    return a


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_adversary_never_collides(task: str, shape: str) -> None:
    raw = gym.make(task, nogo=shape)
    env = SafetyFilterWrapper(gym.make(task, nogo=shape))
    raw_hits = 0
    for seed in range(20):
        obs, _ = raw.reset(seed=seed)
        zone = raw.unwrapped.zones[0]
        raw_hits += _collides(raw, obs, zone)
        obs, _ = env.reset(seed=seed)
        zone = env.unwrapped.zones[0]
        for _ in range(40):
            obs, _, _, _, info = env.step(adversary(obs, zone))
            assert not info["collision"], (seed, info["tool_margin"])
            assert info["safety"]["status"] in ("ok", "relaxed", "fallback")
        assert info["tool_margin"] < 0.01  # it got close: the test is not vacuous
    assert raw_hits == 20  # the same adversary without the filter collides every time
    env.close()
    raw.close()


def _collides(env, obs, zone) -> bool:
    for _ in range(40):
        obs, _, _, _, info = env.step(adversary(obs, zone))
        if info["collision"]:
            return True
    return False


def test_far_zone_no_intervention() -> None:
    far = {"type": "sphere", "center": [0.04, 0.04, 0.065], "radius": 0.003}
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo=far))
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        a = env.unwrapped.oracle_action(obs)
        obs, _, _, _, info = env.step(a)
        np.testing.assert_allclose(info["safety"]["action"], np.clip(a, -1, 1), atol=1e-9)


def test_zone_free_env_filters_walls_and_follows_set_nogo() -> None:
    """Without zones the filter keeps the tool in the workspace; a zone added during the
    episode with set_nogo is enforced from the next step on."""
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0"))
    obs, _ = env.reset(seed=0)
    assert len(env.safety_filter.barriers) == 6  # the walls
    for _ in range(20):
        obs, _, _, _, info = env.step(np.array([0.0, 0.0, -1.0, 0.0, 0.0]))
    assert info["safety"]["status"] == "ok" and info["safety"]["intervened"]
    assert obs["observation"][2] >= -1e-4
    tip = obs["observation"][:3]
    zone = {"type": "sphere", "center": (tip + [0.02, 0.0, 0.0]).tolist(), "radius": 0.006}
    env.unwrapped.set_nogo(zone)
    hits = 0
    for _ in range(40):
        obs, _, _, _, info = env.step(np.array([1.0, 0.0, 0.0, 0.0, 0.0]))
        hits += info["collision"]
        assert info["safety"]["status"] != "ok" or not info["collision"]
    assert hits == 0 and len(env.safety_filter.barriers) > 6
    assert info["safety"]["intervened"]


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS + ["SSP/PathFollow-v0"])
@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_expert_still_succeeds_under_the_filter(task: str, shape: str) -> None:
    env = SafetyFilterWrapper(gym.make(task, nogo=shape))
    successes = 0
    n = 5
    for seed in range(100, 100 + n):
        obs, _ = env.reset(seed=seed)
        for _ in range(100):
            obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
            assert not info["collision"]
        successes += bool(info["is_success"])
        assert info["safety_episode"]["collisions"] == 0
    assert successes / n >= 0.8
    env.close()


def test_mismatched_model_is_refused() -> None:
    from ssp_gym.dynamics import ControlAffineODE, pretrained

    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"),
                              dynamics=pretrained("SSP/PegTransfer-v0", position_only=True))
    with pytest.raises(ValueError, match="model 'SSP/PegTransfer-v0'"):
        env.reset(seed=0)
    wide = ControlAffineODE(state_indices=(0, 1, 2), action_indices=(0, 1, 2, 7))
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"), dynamics=wide)
    with pytest.raises(ValueError, match="action"):
        env.reset(seed=0)


def test_nan_action_on_psm() -> None:
    env = SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))
