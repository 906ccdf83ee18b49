"""A checkpoint that declares layer sizes its tensors do not have is refused before the
declared layers are allocated (dynamics models and every policy file)."""

from __future__ import annotations

import json
import resource
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from ssp_gym.checkpoint_shapes import check_shapes_first
from ssp_gym.dynamics import ControlAffineODE
from ssp_gym.file_identity import with_checksum
from ssp_gym.policies.bc import BCPolicy
from ssp_gym.policies.diffusion import DiffusionPolicy
from ssp_gym.policies.registry import load_policy

HUGE = [12000, 12000]  # 144 M parameters: about 0.6 GB in float32, 1.2 GB in float64
OBS = {"observation": np.zeros(13), "achieved_goal": np.zeros(3), "desired_goal": np.zeros(3)}


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _rewrite_meta(src: Path, dst: Path, key: str, change: dict[str, Any]) -> Path:
    payload = torch.load(src, weights_only=True)
    meta = json.loads(payload[key])
    meta.update(change)
    # sealed again, as a crafted file would be: the shape check behind the checksum must hold
    payload[key] = json.dumps(with_checksum(meta, payload["tensors"]))
    torch.save(payload, dst)
    return dst


def test_dynamics_checkpoint_declaring_huge_layers_is_refused_without_allocating(
        tmp_path: Path) -> None:
    good = tmp_path / "good.pt"
    ControlAffineODE().save(good)
    evil = _rewrite_meta(good, tmp_path / "evil.pt", "metadata_json", {"hidden": HUGE})
    assert evil.stat().st_size < 100_000
    before = _max_rss_mb()
    with pytest.raises(ValueError, match="do not match the architecture"):
        ControlAffineODE.load(evil)
    assert _max_rss_mb() - before < 200  # the declared layers would take over 1 GB
    assert ControlAffineODE.load(good).hidden == (64,)


@pytest.mark.parametrize("kind", ["bc", "dp"])
def test_policy_file_declaring_huge_layers_is_refused_without_allocating(
        tmp_path: Path, kind: str) -> None:
    if kind == "bc":
        pol = BCPolicy(13, 3, np.zeros(16), np.ones(16), 5, [16, 16], 0)
    else:  # the MLP denoiser: its widths are the metadata's "hidden"
        pol = DiffusionPolicy(13, 3, np.zeros(16), np.ones(16), -np.ones(5), np.ones(5),
                              denoiser="mlp", hidden=[16, 16])
    good = pol.save(tmp_path / "good.pt")
    evil = _rewrite_meta(good, tmp_path / "evil.pt", "meta", {"hidden": HUGE})
    before = _max_rss_mb()
    with pytest.raises(ValueError, match="do not match the architecture its metadata declares"):
        load_policy(evil)
    assert _max_rss_mb() - before < 200
    action, _ = load_policy(good).predict(OBS)
    assert action.shape == (5,)


@pytest.mark.parametrize(("algo", "change", "match"), [
    ("sac", {"net_arch": HUGE}, "net_arch .* declared"),
    ("td3", {"net_arch": HUGE}, "net_arch .* declared"),
    ("sac", {"n_critics": 5000}, "n_critics 5000 declared"),
])
def test_sb3_policy_file_declaring_other_layers_is_refused_before_building(
        tmp_path: Path, algo: str, change: dict[str, Any], match: str) -> None:
    from gymnasium import spaces
    from stable_baselines3.sac.policies import MultiInputPolicy as SACPolicy
    from stable_baselines3.td3.policies import MultiInputPolicy as TD3Policy

    from ssp_gym.policies.networks import NormalizedGoalExtractor
    from ssp_gym.policies.sb3 import SB3Policy

    box = {"observation": 13, "achieved_goal": 3, "desired_goal": 3}
    obs_space = spaces.Dict({k: spaces.Box(-10, 10, (n,)) for k, n in box.items()})
    kwargs: dict[str, Any] = {"net_arch": [16, 16],
                              "features_extractor_class": NormalizedGoalExtractor,
                              "features_extractor_kwargs": {"mean": [0.0] * 16,
                                                            "std": [1.0] * 16}}
    policy_class = SACPolicy if algo == "sac" else TD3Policy
    sb3 = policy_class(obs_space, spaces.Box(-1, 1, (5,)), lambda _: 1e-3, **kwargs)
    good = SB3Policy(algo, sb3, [16, 16], 2).save(tmp_path / "good.pt")
    evil = _rewrite_meta(good, tmp_path / "evil.pt", "meta", change)
    before = _max_rss_mb()
    with pytest.raises(ValueError, match=match):
        load_policy(evil)
    assert _max_rss_mb() - before < 200
    assert load_policy(good).predict(OBS)[0].shape == (5,)


def test_matching_file_loads_and_the_real_build_runs_once_after_the_dry_run() -> None:
    devices = []

    def build() -> torch.Tensor:
        t = torch.zeros(3)
        devices.append(t.device.type)
        return t

    out = check_shapes_first(build, "x.pt")
    assert devices == ["meta", "cpu"] and out.device.type == "cpu"


def test_loader_errors_of_the_dry_run_keep_their_own_message() -> None:
    def build() -> None:
        raise ValueError("hidden must list positive layer widths")

    with pytest.raises(ValueError, match="^hidden must list"):
        check_shapes_first(build, "x.pt")
