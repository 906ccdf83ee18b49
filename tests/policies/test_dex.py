"""DEX: the expert regression by hand, and a short run with a finite critic loss."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.policies import DEX, DemoExpert, Demonstrations


def test_expert_matches_hand_computation() -> None:
    states = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [5.0, 5.0]])
    actions = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0], [0.5, 0.5]])
    # Unit normalisation so that distances are the raw Euclidean ones.
    expert = DemoExpert(states, actions, k=3, mean=np.zeros(2), std=np.ones(2))
    s = np.array([0.5, 0.5])
    # The three nearest: (0,0) and (1,0) at sqrt(0.5), (0,2) at sqrt(0.25 + 2.25).
    d = np.array([math.sqrt(0.5), math.sqrt(0.5), math.sqrt(2.5)])
    w = np.exp(-d)
    hand = (w[0] * actions[0] + w[1] * actions[1] + w[2] * actions[2]) / w.sum()
    np.testing.assert_allclose(expert(s), hand, rtol=1e-12)
    # Batched, and normalisation applied before the distances.
    scaled = DemoExpert(states * [2.0, 1.0], actions, k=3, mean=np.zeros(2), std=[2.0, 1.0])
    np.testing.assert_allclose(scaled(np.array([[1.0, 0.5]]))[0], hand, rtol=1e-12)


def test_expert_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="same N"):
        DemoExpert(np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="k must be"):
        DemoExpert(np.zeros((3, 2)), np.zeros((3, 2)), k=0)
    with pytest.raises(ValueError, match="entries"):
        DemoExpert(np.zeros((3, 2)), np.zeros((3, 2)))(np.zeros(3))


def test_dex_runs_with_finite_critic_loss(reach_demos: Demonstrations) -> None:
    env = gym.make("SSP/NeedleReach-v0")
    model = DEX(env, reach_demos.subset(3), seed=0, learning_starts=50, batch_size=32,
                net_arch=(64, 64))
    assert model.replay_buffer.size() == 300  # the prefilled demonstrations
    model.learn(300)
    assert math.isfinite(model.last_critic_loss)
    assert math.isfinite(model.last_actor_loss)
    assert model.num_timesteps == 300
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (5,) and np.all(np.abs(action) <= 1.0)


def test_expert_equals_brute_force_on_random_data() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(200, 6)) * [1.0, 2.0, 0.5, 1.0, 3.0, 1.0]
    actions = rng.uniform(-1, 1, size=(200, 5))
    expert = DemoExpert(states, actions, k=5)
    queries = rng.normal(size=(50, 6))
    z = (states - expert.mean) / expert.std
    zq = (queries - expert.mean) / expert.std
    dist = np.linalg.norm(zq[:, None, :] - z[None, :, :], axis=2)
    nearest = np.argsort(dist, axis=1)[:, :5]
    d = np.take_along_axis(dist, nearest, axis=1)
    w = np.exp(-d) / np.exp(-d).sum(axis=1, keepdims=True)
    brute = np.einsum("bk,bkm->bm", w, actions[nearest])
    np.testing.assert_allclose(expert(queries), brute, rtol=1e-10, atol=1e-12)
