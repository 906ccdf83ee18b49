"""Diffusion policy: schedule, overfitting a tiny dataset, seeded sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ssp_gym.policies import DemoEpisode, Demonstrations, DiffusionConfig, train_diffusion
from ssp_gym.policies.diffusion import DiffusionPolicy, cosine_schedule


def _tiny_demos(n: int = 16, seed: int = 0) -> Demonstrations:
    rng = np.random.default_rng(seed)
    obs = {"observation": rng.normal(size=(n + 1, 4)), "achieved_goal": rng.normal(size=(n + 1, 3)),
           "desired_goal": rng.normal(size=(n + 1, 3))}
    actions = np.tanh(obs["observation"][:-1, :2] @ rng.normal(size=(2, 5)))
    return Demonstrations([DemoEpisode(obs, actions)])


def test_cosine_schedule() -> None:
    betas = cosine_schedule(100)
    assert betas.shape == (100,)
    assert torch.all(betas > 0) and torch.all(betas <= 0.999)
    alpha_bar = torch.cumprod(1 - betas, 0)
    assert alpha_bar[0] > 0.99 and alpha_bar[-1] < 1e-3


def test_overfits_tiny_dataset() -> None:
    demos = _tiny_demos()
    cfg = DiffusionConfig(epochs=1500, batch_size=16, lr=2e-3, hidden=(128, 128),
                          num_train_steps=20, inference_steps=20)
    pol, losses = train_diffusion(demos, cfg)
    first = np.mean(losses[:10])
    last = np.mean(losses[-50:])
    assert last < first / 10, (first, last)
    # The sampled actions land near the demonstrated ones.
    obs, actions = demos.pairs()
    pred, _ = pol.predict(obs)
    assert np.mean(np.abs(pred - actions)) < 0.2


def test_seeded_sampling_and_steps() -> None:
    demos = _tiny_demos()
    pol, _ = train_diffusion(demos, DiffusionConfig(epochs=2, batch_size=8, eta=1.0))
    obs, _ = demos.pairs()
    a1, _ = pol.predict(obs, deterministic=True)
    a2, _ = pol.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    b1, _ = pol.predict(obs, deterministic=False)
    b2, _ = pol.predict(obs, deterministic=False)
    assert not np.array_equal(b1, b2)
    pol.set_inference_steps(3)
    assert pol.predict(obs)[0].shape == a1.shape
    with pytest.raises(ValueError, match="inference_steps"):
        pol.set_inference_steps(0)
    with pytest.raises(ValueError, match="inference_steps"):
        DiffusionPolicy(4, 3, np.zeros(7), np.ones(7), num_train_steps=10, inference_steps=11)
