"""Every user error of ``ssp-gym`` is one line ``ssp-gym <cmd>: error: ...`` on stderr and exit
status 2, without a traceback; ``--debug`` shows it; ``--version``; ``--json`` is strict JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import ssp_gym
from ssp_gym.cli import main
from ssp_gym.outputs import json_dumps, json_safe


def _error_line(capsys: pytest.CaptureFixture[str], command: str) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"ssp-gym {command}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``argv``; it must fail with status 2 (returned, or argparse's SystemExit)."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    return _error_line(capsys, argv[0])


@pytest.mark.parametrize(("argv", "match"), [
    (["collect", "--env", "SSP/NeedleReach-v0", "--episodes", "-1"],
     "argument --episodes: must be >= 1, got -1"),
    (["collect", "--env", "SSP/NeedleReach-v0", "--episodes", "ten"],
     "argument --episodes: expected an integer, got 'ten'"),
    (["train", "--algo", "bc", "--env", "SSP/NeedleReach-v0", "--nogo", "cube"],
     "argument --nogo: must be none, sphere, cylinder"),
    (["benchmark", "--workers", "-3"], "argument --workers: must be >= 0"),
    (["evaluate", "--policy", "p.pt"], "the following arguments are required: --env"),
])
def test_argument_errors_are_one_line(argv: list[str], match: str,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    line = _fails(argv, capsys)
    assert match in line
    assert line.endswith(f"(see ssp-gym {argv[0]} --help)")


def test_runtime_user_errors_are_one_line(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "datasets"
    line = _fails(["collect", "--env", "SSP/Nope-v0", "--episodes", "1", "--root", str(root)],
                  capsys)
    assert "Nope" in line
    line = _fails(["benchmark", "--profile", "nonexistent"], capsys)
    assert "no benchmark profile 'nonexistent'" in line
    line = _fails(["evaluate", "--policy", str(tmp_path / "missing.pt"), "--env",
                   "SSP/NeedleReach-v0"], capsys)
    assert "no policy file at" in line
    line = _fails(["train-dynamics", "--dataset", "ssp/None/expert-v0", "--root", str(root),
                   "--out", str(tmp_path / "m.pt")], capsys)
    assert "no Minari dataset 'ssp/None/expert-v0'" in line
    bad = tmp_path / "bad.toml"
    bad.write_text("[filter]\ngamma = \"ten\"\n")
    line = _fails(["benchmark", "--config", str(bad)], capsys)
    assert str(bad) in line and "[filter] gamma must be a positive number" in line
    assert not root.exists() or not any(root.iterdir())


def test_collect_errors_leave_nothing_behind(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    import minari

    from ssp_gym.data import dataset_root

    root = tmp_path / "datasets"
    common = ["--env", "SSP/NeedleReach-v0", "--episodes", "1", "--steps", "2", "--root",
              str(root), "--no-progress"]
    line = _fails(["collect", *common, "--dataset-id", "bad_id"], capsys)
    assert "dataset_id must look like [namespace/]name-vN" in line
    assert not (root / "bad_id").exists()
    assert main(["collect", *common, "--dataset-id", "tests/reach-v0"]) == 0
    capsys.readouterr()
    line = _fails(["collect", *common, "--dataset-id", "tests/reach-v0"], capsys)
    assert "already exists" in line and "--overwrite" in line
    with dataset_root(root):
        assert list(minari.list_local_datasets()) == ["tests/reach-v0"]


def test_debug_shows_the_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="no benchmark profile"):
        main(["--debug", "benchmark", "--profile", "nonexistent"])
    with pytest.raises(ValueError, match="no benchmark profile"):
        main(["benchmark", "--profile", "nonexistent", "--debug"])  # after the command too


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"ssp-gym {ssp_gym.__version__}"


def _strict_json(text: str) -> object:
    def refuse(name: str) -> None:
        raise AssertionError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_evaluate_json_is_strict_json_with_null_for_an_infinite_margin(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "clf"
    assert main(["train", "--algo", "clf", "--env", "SSP/NeedleReach-v0", "--out", str(out),
                 "--eval-every", "0", "--final-episodes", "0", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--policy", str(out / "policy.pt"), "--env", "SSP/NeedleReach-v0",
                 "--episodes", "1", "--json"]) == 0
    res = _strict_json(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["min_safe_margin"] is None  # no zone: infinite margin
    assert res["episodes"] == 1 and 0.0 <= res["success"] <= 1.0


def test_json_safe_replaces_every_non_finite_float() -> None:
    import numpy as np

    value = {"a": float("inf"), "b": [1.0, float("nan"), (-float("inf"),)],
             "c": np.array([1.0, np.inf]), "d": np.float64(2.5), "e": "inf"}
    assert json_safe(value) == {"a": None, "b": [1.0, None, [None]], "c": [1.0, None],
                                "d": 2.5, "e": "inf"}
    assert _strict_json(json_dumps(value)) == json_safe(value)


@pytest.mark.slow
def test_console_script_exit_status_and_stderr(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    run = subprocess.run([sys.executable, "-m", "ssp_gym.cli", "benchmark", "--profile", "nope"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 2
    assert run.stderr.strip().splitlines() == [
        run.stderr.strip()] and run.stderr.startswith("ssp-gym benchmark: error: ")
    run = subprocess.run([sys.executable, "-m", "ssp_gym.cli", "--debug", "benchmark",
                          "--profile", "nope"], capture_output=True, text=True, env=env,
                         timeout=120)
    assert run.returncode == 1 and "Traceback" in run.stderr
