"""Behaviour policies for collection: seeded, distinct, covering the action box."""

from __future__ import annotations

import numpy as np
import pytest
from _toy_env import ToyReachEnv

from ssp_gym.data.behaviours import BEHAVIOURS, make_behaviour


def _actions(policy, env, episode: int, steps: int = 30) -> np.ndarray:
    policy.begin_episode(episode)
    obs, _ = env.reset(seed=episode)
    out = []
    for _ in range(steps):
        a = policy(obs)
        out.append(a)
        obs, *_ = env.step(a)
    return np.array(out)


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_behaviours_are_seeded_per_episode(behaviour):
    env = ToyReachEnv()
    p = make_behaviour(env, behaviour, noise=0.2, seed=3)
    first = _actions(p, env, 1)
    _actions(p, env, 0)  # what came before does not matter
    np.testing.assert_array_equal(_actions(p, env, 1), first)
    np.testing.assert_array_equal(_actions(make_behaviour(env, behaviour, noise=0.2, seed=3),
                                           env, 1), first)
    assert np.all(first >= -1) and np.all(first <= 1)
    if behaviour != "expert":
        other = _actions(make_behaviour(env, behaviour, noise=0.2, seed=4), env, 1)
        assert not np.allclose(other, first)


def test_noisy_expert_differs_from_the_expert_by_about_the_noise():
    env = ToyReachEnv()
    obs, _ = env.reset(seed=0)
    expert = np.asarray(env.oracle_action(obs))
    noisy = make_behaviour(env, "noisy-expert", noise=0.1, seed=0)
    acts = np.array([noisy(obs) for _ in range(2000)])
    assert not np.allclose(acts, expert)
    inside = np.abs(expert) < 0.7  # away from the clip the noise is unbiased with std 0.1
    assert np.allclose(acts.mean(axis=0)[inside], expert[inside], atol=0.02)
    assert np.allclose(acts.std(axis=0)[inside], 0.1, atol=0.01)
    np.testing.assert_array_equal(make_behaviour(env, "expert")(obs),
                                  np.clip(expert, -1, 1))


def test_random_covers_the_box():
    env = ToyReachEnv()
    p = make_behaviour(env, "random", seed=0)
    obs, _ = env.reset(seed=0)
    acts = np.array([p(obs) for _ in range(5000)])
    assert np.all(acts >= env.action_space.low) and np.all(acts <= env.action_space.high)
    assert np.all(acts.min(axis=0) < -0.99) and np.all(acts.max(axis=0) > 0.99)
    hist, _ = np.histogram(acts[:, 0], bins=10, range=(-1, 1))
    assert hist.min() > 400  # uniform: 500 per bin


def test_mixed_cycles_through_the_three():
    p = make_behaviour(ToyReachEnv(), "mixed", seed=0)
    assert [p.kind_of_episode(i) for i in range(4)] == [
        "expert", "noisy-expert", "random", "expert"]
    p.begin_episode(2)
    assert p.kind == "random"


def test_bad_arguments_are_refused():
    env = ToyReachEnv()
    with pytest.raises(ValueError, match="behaviour must be one of"):
        make_behaviour(env, "greedy")
    with pytest.raises(ValueError, match="noise"):
        make_behaviour(env, "noisy-expert", noise=0.0)
    with pytest.raises(ValueError, match="noise"):
        make_behaviour(env, "random", noise=-1.0)
    with pytest.raises(ValueError, match="index"):
        make_behaviour(env, "random").begin_episode(-1)


class _WalledToy(ToyReachEnv):
    """The toy env with the workspace attributes the SSP tasks expose."""

    workspace_low = np.array([-0.06, -0.06, -0.06])
    workspace_high = np.array([0.06, 0.06, 0.06])
    max_position_step = 0.01
    max_yaw_step = 0.05


@pytest.mark.parametrize("behaviour", ["random", "noisy-expert"])
def test_targets_stay_inside_the_workspace(behaviour):
    env = _WalledToy()
    u = env.unwrapped

    def outside(policy) -> int:
        n = 0
        for ep in range(3):
            policy.begin_episode(ep)
            obs, _ = env.reset(seed=ep)
            for _ in range(60):
                a = policy(obs)
                target = obs["observation"][:3] + u.max_position_step * a[:3]
                n += bool(np.any((target < u.workspace_low - 1e-12)
                                 | (target > u.workspace_high + 1e-12)))
                obs, *_ = env.step(a)
        return n

    assert outside(make_behaviour(env, behaviour, noise=0.5, seed=1)) == 0
    assert outside(make_behaviour(env, behaviour, noise=0.5, seed=1,
                                  inside_workspace=False)) > 0
