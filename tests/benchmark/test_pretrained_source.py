"""A profile's ``pretrained`` policies are evaluated from the shipped files, not trained."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from ssp_gym.benchmark import load_config, run_benchmark
from ssp_gym.policies import BCConfig, Demonstrations, demonstrations, save_compact, train_bc


@pytest.fixture(scope="module")
def shipped_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding one tiny shipped BC policy for NeedleReach."""
    root = tmp_path_factory.mktemp("shipped")
    demos: Demonstrations = demonstrations("SSP/NeedleReach-v0", 3, root=str(root / "minari"),
                                           progress=False)
    pol, _ = train_bc(demos, BCConfig(epochs=2, hidden=(16,)))
    save_compact(pol, root / "bc-NeedleReach.pt")
    return root


def _profile(**changes: object):
    cfg = load_config("quick")
    base = dict(tasks=["NeedleReach"], zones=["sphere"], policies=["clf", "bc"], safety=[False],
                pretrained=["bc"], seeds=[0], rollouts=1, demos=4, paths={"enabled": False},
                workers=1, budgets={"bc": 10})
    base.update(changes)
    return dataclasses.replace(cfg, **base)


def test_shipped_policy_is_evaluated_and_nothing_trained(
    shipped_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SSP_GYM_PRETRAINED_DIR", str(shipped_dir))
    cfg = _profile()
    assert cfg.trained_policies == []
    run = run_benchmark(cfg, tmp_path / "out", progress=False, report=False)
    assert run.computed.get("train", 0) == 0
    assert not any((tmp_path / "out" / "policies").iterdir())
    bc = [c for c in run.cells if c["cell"]["algo"] == "bc"]
    assert len(bc) == 1 and bc[0]["cell"]["policy_path"] == str(shipped_dir / "bc-NeedleReach.pt")
    assert len(bc[0]["rows"]) == 1
    # a regenerated file is a new cache key: the cell is evaluated again
    again = run_benchmark(cfg, tmp_path / "out", progress=False, report=False)
    assert again.computed["evaluate"] == 0
    pol, _ = train_bc(demonstrations("SSP/NeedleReach-v0", 3, root=str(shipped_dir / "minari"),
                                     progress=False), BCConfig(epochs=3, hidden=(16,), seed=1))
    save_compact(pol, shipped_dir / "bc-NeedleReach.pt")
    third = run_benchmark(cfg, tmp_path / "out", progress=False, report=False)
    assert third.computed["evaluate"] == 1
    # the report says where the policies came from and what the error columns are
    run_benchmark(cfg, tmp_path / "out", progress=False)
    head = (tmp_path / "out" / "results.md").read_text().split("## ")[0]
    assert "training budgets: none (BC: the shipped pretrained policies)" in head
    assert "the largest per-step L1 derivative" in head


def test_missing_shipped_policy_and_bad_entries(
    shipped_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SSP_GYM_PRETRAINED_DIR", str(shipped_dir))
    with pytest.raises(ValueError, match="none is shipped for SSP/PegTransfer-v0.*--train"):
        run_benchmark(_profile(tasks=["PegTransfer"]), tmp_path / "o", progress=False)
    with pytest.raises(ValueError, match="pretrained must name trained policies"):
        _profile(pretrained=["clf"])
    with pytest.raises(ValueError, match="pretrained must name trained policies"):
        _profile(pretrained=["dex"])  # not among the profile's policies
