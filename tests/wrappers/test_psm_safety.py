"""The default safety stack on the PSM tasks with the shipped models: ground-truth collisions are
counted by the env at every physics substep over all checked tool points."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from shells import SHELLS, Shells

import ssp_gym  # noqa: F401

TASKS = ["SSP/NeedleReach-v0", "SSP/NeedlePick-v0", "SSP/GauzeRetrieve-v0", "SSP/PegTransfer-v0"]


def adversary(obs: dict, zone) -> np.ndarray:
    """Full speed straight at the zone centre."""
    d = zone.center - obs["observation"][:3]
    a = np.zeros(5)
    a[:3] = d / np.abs(d).max()
    return a


def _filtered(shell: str, task: str, n: int = 1, **env_kwargs) -> Shells:
    return Shells(shell, lambda: gym.make(task, **env_kwargs), n)


@pytest.mark.slow
@pytest.mark.parametrize("shell", SHELLS)
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_adversary_never_collides(shell: str, task: str, shape: str) -> None:
    raw = gym.make(task, nogo=shape)
    env = _filtered(shell, task, n=2, nogo=shape)
    raw_hits = 0
    for seed in range(0, 20, 2):
        for k in range(2):
            obs, _ = raw.reset(seed=seed + k)
            raw_hits += _collides(raw, obs, raw.unwrapped.zones[0])
        obs = env.reset(seed=seed)
        zones = [env.unwrapped(k).zones[0] for k in range(2)]
        for _ in range(40):
            obs, infos, _ = env.step([adversary(o, z) for o, z in zip(obs, zones)])
            for info in infos:
                assert not info["collision"], (seed, info["tool_margin"])
                assert info["safety"]["status"] in ("ok", "relaxed", "fallback")
        for info in infos:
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


@pytest.mark.parametrize("shell", SHELLS)
def test_far_zone_no_intervention(shell: str) -> None:
    far = {"type": "sphere", "center": [0.04, 0.04, 0.065], "radius": 0.003}
    env = _filtered(shell, "SSP/NeedleReach-v0", nogo=far)
    obs = env.reset(seed=0)[0]
    for _ in range(30):
        a = env.unwrapped().oracle_action(obs)
        obs, info = env.step_one(a)
        np.testing.assert_allclose(info["safety"]["action"], np.clip(a, -1, 1), atol=1e-9)
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_zone_free_env_filters_walls_and_follows_set_nogo(shell: str) -> None:
    """Without zones the filter keeps the tool in the workspace; a zone added during the
    episode with set_nogo is enforced from the next step on."""
    env = _filtered(shell, "SSP/NeedleReach-v0")
    obs = env.reset(seed=0)[0]
    assert len(env.barriers()) == 6  # the walls
    for _ in range(20):
        obs, info = env.step_one(np.array([0.0, 0.0, -1.0, 0.0, 0.0]))
    assert info["safety"]["status"] == "ok" and info["safety"]["intervened"]
    assert obs["observation"][2] >= -1e-4
    tip = obs["observation"][:3]
    zone = {"type": "sphere", "center": (tip + [0.02, 0.0, 0.0]).tolist(), "radius": 0.006}
    env.unwrapped().set_nogo(zone)
    hits = 0
    for _ in range(40):
        obs, info = env.step_one(np.array([1.0, 0.0, 0.0, 0.0, 0.0]))
        hits += info["collision"]
        assert info["safety"]["status"] != "ok" or not info["collision"]
    assert hits == 0 and len(env.barriers()) > 6
    assert info["safety"]["intervened"]
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("shell", SHELLS)
@pytest.mark.parametrize("task", TASKS + ["SSP/PathFollow-v0"])
@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_expert_still_succeeds_under_the_filter(shell: str, task: str, shape: str) -> None:
    env = _filtered(shell, task, nogo=shape)
    successes = 0
    n = 5
    for seed in range(100, 100 + n):
        obs = env.reset(seed=seed)[0]
        for _ in range(100):
            obs, infos, done = env.step([env.unwrapped().oracle_action(obs)])
            obs, info = obs[0], infos[0]
            assert not info["collision"]
            if done[0]:
                break
        successes += bool(info["is_success"])
        assert info["safety_episode"]["collisions"] == 0
    assert successes / n >= 0.8
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_mismatched_model_is_refused(shell: str) -> None:
    from ssp_gym.dynamics import ControlAffineODE, pretrained

    with pytest.raises(ValueError, match="model 'SSP/PegTransfer-v0'"):
        Shells(shell, lambda: gym.make("SSP/NeedleReach-v0", nogo="sphere"),
               dynamics=pretrained("SSP/PegTransfer-v0", position_only=True)).reset(seed=0)
    wide = ControlAffineODE(state_indices=(0, 1, 2), action_indices=(0, 1, 2, 7))
    with pytest.raises(ValueError, match="action"):
        Shells(shell, lambda: gym.make("SSP/NeedleReach-v0", nogo="sphere"),
               dynamics=wide).reset(seed=0)


@pytest.mark.parametrize("shell", SHELLS)
def test_nan_action_on_psm(shell: str) -> None:
    env = _filtered(shell, "SSP/NeedlePick-v0", nogo="cylinder")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step_one(np.array([np.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="shape"):
        env.step_one(np.zeros(4))
    env.close()
