"""``ssp-gym train --algo ppo --n-envs N`` and SB3 model zips that SB3's own ``load`` reads."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.cli import main
from ssp_gym.policies.registry import load_policy
from ssp_gym.policies.sb3 import SB3Policy, export_sb3_zip


@pytest.fixture(autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _observations(n: int = 3) -> list[dict[str, np.ndarray]]:
    env = gym.make("SSP/NeedleReach-v0")
    out = [env.reset(seed=s)[0] for s in range(n)]
    env.close()
    return out


def _same_actions(sb3_model, policy) -> None:
    for obs in _observations():
        expected, _ = policy.predict(obs, deterministic=True)
        got, _ = sb3_model.predict(obs, deterministic=True)
        np.testing.assert_allclose(got, expected, atol=1e-6)


@pytest.mark.slow
def test_train_ppo_on_the_batched_filter_writes_both_formats(
        demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stable_baselines3 import PPO

    out = tmp_path / "ppo"
    rc = main(["train", "--algo", "ppo", "--env", "SSP/NeedleReach-v0", "--nogo", "sphere",
               "--safety", "--n-envs", "2", "--steps", "32", "--demos", "2", "--out", str(out),
               "--eval-every", "16", "--eval-episodes", "1", "--final-episodes", "1",
               "--checkpoint-every", "16", "--demo-root", str(demo_root), "--no-progress",
               "--sb3-zip"])
    assert rc == 0
    assert (out / "policy.pt").is_file() and (out / "model.zip").is_file()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_16.pt",
                                                                        "step_32.pt"]
    policy = load_policy(out / "policy.pt", "ppo")
    assert isinstance(policy, SB3Policy) and policy.algo == "ppo"
    _same_actions(PPO.load(out / "model.zip", device="cpu"), policy)
    capsys.readouterr()
    assert main(["evaluate", "--policy", str(out / "policy.pt"), "--env",
                 "SSP/NeedleReach-v0", "--nogo", "sphere", "--episodes", "1"]) == 0


@pytest.mark.slow
def test_train_sac_sb3_zip_loads_with_sac_load(demo_root: Path, tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    out = tmp_path / "sac"
    assert main(["train", "--algo", "sac", "--env", "SSP/NeedleReach-v0", "--steps", "20",
                 "--demos", "2", "--out", str(out), "--eval-every", "0", "--final-episodes",
                 "0", "--checkpoint-every", "0", "--resume-every", "0", "--demo-root",
                 str(demo_root), "--no-progress", "--sb3-zip"]) == 0
    model = SAC.load(out / "model.zip", device="cpu")  # no env needed
    _same_actions(model, load_policy(out / "policy.pt"))


@pytest.mark.parametrize("algo", ["td3", "ppo"])
def test_export_command_writes_a_zip_sb3_loads(tmp_path: Path, algo: str) -> None:
    from gymnasium import spaces
    from stable_baselines3 import PPO, TD3
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy
    from stable_baselines3.td3.policies import MultiInputPolicy as TD3Policy

    from ssp_gym.policies.networks import NormalizedGoalExtractor

    env = gym.make("SSP/NeedleReach-v0")
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    assert isinstance(obs_space, spaces.Dict)
    rng = np.random.default_rng(0)
    kwargs = {"net_arch": [8, 8], "features_extractor_class": NormalizedGoalExtractor,
              "features_extractor_kwargs": {"mean": rng.normal(size=16).tolist(),
                                            "std": rng.uniform(0.5, 2, 16).tolist()}}
    cls = TD3Policy if algo == "td3" else MultiInputActorCriticPolicy
    if algo == "td3":
        kwargs["n_critics"] = 1
    sb3 = cls(obs_space, act_space, lambda _: 1e-3, **kwargs)
    path = SB3Policy(algo, sb3, [8, 8], 1).save(tmp_path / "policy.pt")
    zip_path = tmp_path / "model.zip"
    assert main(["export", "--policy", str(path), "--out", str(zip_path)]) == 0
    model = (TD3 if algo == "td3" else PPO).load(zip_path, device="cpu")
    _same_actions(model, load_policy(path))
    assert export_sb3_zip(path, tmp_path / "again") == tmp_path / "again.zip"


def test_bad_combinations_are_refused_before_training(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--algo", "bc", "--env", "SSP/NeedleReach-v0", "--sb3-zip",
                 "--out", str(tmp_path / "bc")]) == 2
    assert "--sb3-zip needs an SB3 algorithm" in capsys.readouterr().err
    assert main(["train", "--algo", "bc", "--env", "SSP/NeedleReach-v0", "--n-envs", "2",
                 "--out", str(tmp_path / "bc2")]) == 2  # offline: one env (RL takes several)
    assert "n_envs" in capsys.readouterr().err
    assert not (tmp_path / "bc").exists() and not (tmp_path / "bc2").exists()
    assert main(["export", "--policy", str(tmp_path / "none.pt"), "--out",
                 str(tmp_path / "m.zip")]) == 2
    assert "no policy file" in capsys.readouterr().err
