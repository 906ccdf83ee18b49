"""``ssp-gym train`` / ``ssp-gym evaluate``: help texts and a tiny run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ssp_gym.cli import main


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--env" in text and "--safety" in text and "--nogo" in text


def test_tiny_train_and_evaluate(demo_root: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    rc = main(["train", "--algo", "bc", "--env", "SSP/NeedleReach-v0", "--steps", "20",
               "--demos", "2", "--out", str(out), "--eval-every", "10", "--eval-episodes", "1",
               "--final-episodes", "1", "--checkpoint-every", "10", "--demo-root",
               str(demo_root), "--no-progress"])
    assert rc == 0
    assert (out / "policy.pt").is_file()
    assert list((out / "checkpoints").glob("step_*.pt"))
    assert list((out / "tb").iterdir())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algo"] == "bc" and summary["seconds_per_10k_steps"] > 0
    assert json.loads((out / "evaluations.json").read_text())
    capsys.readouterr()
    rc = main(["evaluate", "--policy", str(out / "policy.pt"), "--algo", "bc", "--env",
               "SSP/NeedleReach-v0", "--nogo", "sphere", "--episodes", "1", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(res) >= {"success", "success_no_violation", "collision_rate", "min_safe_margin"}
    assert res["min_safe_margin"] < float("inf")


def test_tiny_rl_train_under_safety(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "td3"
    rc = main(["train", "--algo", "td3", "--env", "SSP/NeedleReach-v0", "--nogo", "sphere",
               "--safety", "--steps", "30", "--demos", "2", "--out", str(out), "--eval-every",
               "0", "--final-episodes", "1", "--checkpoint-every", "0", "--demo-root",
               str(demo_root), "--no-progress"])
    assert rc == 0
    rc = main(["evaluate", "--policy", str(out / "policy.pt"), "--env", "SSP/NeedleReach-v0",
               "--nogo", "sphere", "--safety", "--episodes", "1"])
    assert rc == 0


def test_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["train", "--algo", "a2c", "--env", "SSP/NeedleReach-v0"])
    with pytest.raises(SystemExit):
        main(["train", "--algo", "bc", "--env", "SSP/NeedleReach-v0", "--nogo", "cube"])
    capsys.readouterr()
    # user errors while running: one line on stderr, exit status 2 (ssp_gym.cli)
    assert main(["train", "--algo", "clf", "--env", "SSP/Nope-v0", "--out",
                 str(tmp_path / "x")]) == 2
    assert "unknown env id" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert main(["train", "--algo", "clf", "--env", "SSP/NeedleReach-v0", "--safety", "--out",
                 str(tmp_path / "y")]) == 2
    assert "--nogo" in capsys.readouterr().err
