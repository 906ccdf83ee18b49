"""Every policy saves and loads to identical actions; broken files give a clear ValueError."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401
from ssp_gym.policies import (
    BCConfig,
    CLFPolicy,
    Demonstrations,
    DiffusionConfig,
    SB3Policy,
    load_policy,
    make_sb3,
    train_bc,
    train_diffusion,
)

ENV_ID = "SSP/NeedleReach-v0"


def _observations(env: gym.Env, n: int = 5) -> list[dict[str, np.ndarray]]:
    out = []
    obs, _ = env.reset(seed=3)
    for _ in range(n):
        out.append(obs)
        obs, *_ = env.step(env.action_space.sample())
    return out


def _same_actions(a: object, b: object, observations: list[dict[str, np.ndarray]]) -> None:
    for obs in observations:
        np.testing.assert_array_equal(a.predict(obs)[0], b.predict(obs)[0])
    batch = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    if not isinstance(a, CLFPolicy):
        np.testing.assert_array_equal(a.predict(batch)[0], b.predict(batch)[0])


@pytest.mark.parametrize("algo", ["bc", "dp"])
def test_imitation_policies_roundtrip(algo: str, reach_demos: Demonstrations,
                                      tmp_path: Path) -> None:
    demos = reach_demos.subset(2)
    if algo == "bc":
        pol, _ = train_bc(demos, BCConfig(epochs=1, hidden=(32, 32)))
    else:
        pol, _ = train_diffusion(demos, DiffusionConfig(epochs=1, down_dims=(8, 16),
                                                        n_groups=4, inference_steps=5))
    path = pol.save(tmp_path / f"{algo}.pt")
    loaded = load_policy(path, algo)
    assert type(loaded) is type(pol)
    env = gym.make(ENV_ID)
    _same_actions(pol, loaded, _observations(env))


@pytest.mark.parametrize("algo", ["dex", "sac", "ddpg", "td3"])
def test_sb3_policies_roundtrip(algo: str, reach_demos: Demonstrations, tmp_path: Path) -> None:
    env = gym.make(ENV_ID)
    model = make_sb3(algo, env, reach_demos.subset(2), seed=0, net_arch=(32, 32),
                     learning_starts=100, batch_size=16)
    model.learn(110)  # HER samples only once an episode (100 steps) has ended
    pol = SB3Policy.from_model(model, algo)
    path = pol.save(tmp_path / f"{algo}.pt")
    loaded = load_policy(path)
    assert loaded.algo == algo
    observations = _observations(env)
    _same_actions(pol, loaded, observations)
    for obs in observations:  # and the same as the algorithm's own predict
        np.testing.assert_allclose(model.predict(obs, deterministic=True)[0],
                                   loaded.predict(obs)[0], rtol=0, atol=1e-7)


def test_clf_roundtrip(tmp_path: Path) -> None:
    env = gym.make(ENV_ID)
    pol = CLFPolicy(env, beta=12.0, via_radius=0.003, via_patience=4, saturation="qp")
    path = pol.save(tmp_path / "clf.pt")
    loaded = load_policy(path, "clf")
    assert isinstance(loaded, CLFPolicy) and loaded.beta == 12.0
    assert loaded.via_radius == 0.003 and loaded.saturation == "qp" and loaded.via_patience == 4
    with pytest.raises(ValueError, match="bind"):
        loaded.predict(env.reset(seed=0)[0])
    loaded.bind(env)
    _same_actions(pol, loaded, _observations(env))


def test_bad_files(reach_demos: Demonstrations, tmp_path: Path) -> None:
    pol, _ = train_bc(reach_demos.subset(1), BCConfig(epochs=1, hidden=(8,)))
    good = pol.save(tmp_path / "bc.pt")
    with pytest.raises(ValueError, match="not 'dp'"):
        load_policy(good, "dp")
    with pytest.raises(ValueError, match="unknown algorithm"):
        load_policy(good, "a2c")
    with pytest.raises(ValueError, match="no policy file"):
        load_policy(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not a policy" * 10)
    with pytest.raises(ValueError, match="not a readable"):
        load_policy(garbage)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ValueError, match="not a readable"):
        load_policy(truncated)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="not an ssp-gym policy"):
        load_policy(other)
    # A BC file for another task: clear message at predict time.
    obs = {"observation": np.zeros(20), "desired_goal": np.zeros(3)}
    with pytest.raises(ValueError, match="another task"):
        load_policy(good).predict(obs)
    with pytest.raises(ValueError, match="goal dict"):
        pol.predict(np.zeros(13))
