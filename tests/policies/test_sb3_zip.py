"""SB3 model zips read without unpickling: the algorithm from the zip, the same actions as SB3's
own ``load``, and clear refusals."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.policies import SB3ZipPolicy
from ssp_gym.policies.sb3_zip import read_sb3_zip_header

ENV = "SSP/NeedleReach-v0"


@pytest.fixture(scope="module")
def env() -> gym.Env:
    e = gym.make(ENV)
    yield e
    e.close()


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg", "ppo", "a2c"])
def test_same_actions_as_sb3_load(algo: str, env: gym.Env, tmp_path: Path) -> None:
    import stable_baselines3 as sb3

    cls = getattr(sb3, algo.upper())
    kwargs = {"policy_kwargs": {"net_arch": [16, 16]}, "seed": 1, "device": "cpu"}
    if algo in ("sac", "td3", "ddpg"):
        kwargs["buffer_size"] = 10
    path = tmp_path / f"{algo}.zip"
    cls("MultiInputPolicy", env, **kwargs).save(path)  # untrained: the format is the point
    assert read_sb3_zip_header(path)["algo"] == algo
    ours = SB3ZipPolicy(path, env.observation_space, env.action_space)
    theirs = cls.load(path, device="cpu")
    obs, _ = env.reset(seed=3)
    batch = {k: np.stack([v, 0.5 * v]) for k, v in obs.items()}
    for o in (obs, batch):
        np.testing.assert_array_equal(ours.predict(o, deterministic=True)[0],
                                      theirs.predict(o, deterministic=True)[0])
    assert ours.algo == algo


def test_refusals(env: gym.Env, tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    path = tmp_path / "sac.zip"
    SAC("MultiInputPolicy", env, buffer_size=10, policy_kwargs={"net_arch": [8]}).save(path)
    other = gym.make("SSP/PathFollow-v0")  # another observation size
    with pytest.raises(ValueError, match="weights do not fit the env's spaces"):
        SB3ZipPolicy(path, other.observation_space, other.action_space)
    other.close()
    (tmp_path / "not.zip").write_text("hello")
    with pytest.raises(ValueError, match="not a zip file"):
        read_sb3_zip_header(tmp_path / "not.zip")
    with zipfile.ZipFile(tmp_path / "empty.zip", "w") as z:
        z.writestr("readme.txt", "x")
    with pytest.raises(ValueError, match="not an SB3 model"):
        read_sb3_zip_header(tmp_path / "empty.zip")
    with pytest.raises(ValueError, match="no such file"):
        read_sb3_zip_header(tmp_path / "absent.zip")
    # policy_kwargs naming torch's classes: SB3 pickles them, this reader takes them by name
    tanh = SAC("MultiInputPolicy", env, buffer_size=10,
               policy_kwargs={"net_arch": [8], "activation_fn": torch.nn.Tanh})
    tanh.save(tmp_path / "t.zip")
    assert read_sb3_zip_header(tmp_path / "t.zip")["policy_kwargs"]["activation_fn"] is \
        torch.nn.Tanh
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(
        SB3ZipPolicy(tmp_path / "t.zip", env.observation_space, env.action_space).predict(obs)[0],
        tanh.predict(obs, deterministic=True)[0])
    # ... but not a class of its own module (it would have to run the pickle)
    from stable_baselines3.common.torch_layers import CombinedExtractor

    class MyExtractor(CombinedExtractor):
        pass

    SAC("MultiInputPolicy", env, buffer_size=10,
        policy_kwargs={"features_extractor_class": MyExtractor}).save(tmp_path / "x.zip")
    with pytest.raises(ValueError, match="load the model with SB3 yourself in a factory"):
        read_sb3_zip_header(tmp_path / "x.zip")
    # a policy class of another kind (discrete actions)
    with zipfile.ZipFile(path) as z:
        data = json.loads(z.read("data"))
        weights = z.read("policy.pth")
    data["policy_class"]["__module__"] = "stable_baselines3.dqn.policies"
    with zipfile.ZipFile(tmp_path / "dqn.zip", "w") as z:
        z.writestr("data", json.dumps(data))
        z.writestr("policy.pth", weights)
    with pytest.raises(ValueError, match="not one of SB3's continuous-control policies"):
        read_sb3_zip_header(tmp_path / "dqn.zip")
