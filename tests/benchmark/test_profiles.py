"""The shipped profiles are package data: found by name through importlib.resources (also from a
zip), never through the source tree or the current directory; a user's own file by path."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import ssp_gym
from ssp_gym.benchmark.grid.config import find_profile, load_config, profile_names
from ssp_gym.benchmark.stress import (
    PROFILES,
    StressConfig,
    load_stress_config,
    stress_profile_names,
)

PACKAGE = Path(ssp_gym.__file__).resolve().parent
GRID_PROFILES = {"quick", "full", "results", "table2", "random_zones", "clf_qp", "clf_heldout",
                 "dp", "joint_radius", "tube_frames"}


def test_grid_profiles_are_package_data_found_by_name() -> None:
    assert GRID_PROFILES <= set(profile_names())
    for name in profile_names():
        path = Path(str(find_profile(name)))
        assert path.parent == PACKAGE / "benchmark" / "profiles" and path.name == f"{name}.toml"
        assert load_config(name).name == name
    assert not (PACKAGE.parent / "benchmarks" / "quick.toml").exists()  # no copy left outside
    assert load_config("random-zones") == load_config("random_zones")  # the CLI's spelling
    # the stress profiles sit in their own folder: not grid profiles
    assert "stress" not in profile_names()
    assert stress_profile_names() == ["full", "quick", "two_arm"]


def test_unknown_profile_lists_the_shipped_ones() -> None:
    for name in ("nonexistent-profile", "stress/quick", "../quick"):
        with pytest.raises(ValueError, match="no benchmark profile") as info:
            load_config(name)
        assert ", ".join(profile_names()) in str(info.value)
    with pytest.raises(ValueError, match="no stress profile 'quik'; the shipped profiles: "
                                         "full, quick"):
        load_stress_config("quik")


def test_the_current_directory_is_not_searched(tmp_path, monkeypatch) -> None:
    """A ``benchmarks/quick.toml`` where the command runs does not shadow the shipped one."""
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "quick.toml").write_text('policies = ["clf"]\nrollouts = 1\n')
    monkeypatch.chdir(tmp_path)
    assert load_config("quick").rollouts == 5 and load_config("quick").policies != ["clf"]


def test_a_config_path_works(tmp_path, capsys) -> None:
    from ssp_gym.cli import main

    mine = tmp_path / "mine.toml"
    mine.write_text(find_profile("quick").read_text().replace('name = "quick"\n', ""))
    cfg = load_config(mine)
    assert cfg.name == "mine" and cfg.tasks == load_config("quick").tasks
    assert load_config(str(mine)) == cfg
    assert main(["benchmark", "--config", str(mine), "--out", str(tmp_path / "out"),
                 "--status"]) == 0
    assert capsys.readouterr().out.startswith(f"mine in {tmp_path / 'out'}")
    with pytest.raises(ValueError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_stress_profiles_load_as_the_old_dict_built_ones() -> None:
    """The TOML files give the configs the Python dict gave before (so the same units, keys
    and records)."""
    old = {
        "quick": StressConfig(
            "quick", adversaries=("center", "sweep", "bangbang", "overlap"),
            episodes=1, unfiltered_episodes=1, expert_episodes=2, expert_unfiltered_episodes=1,
            reference_episodes=2, chunk=2),
        "full": StressConfig(
            "full", episodes=12, unfiltered_episodes=2, expert_episodes=32,
            expert_unfiltered_episodes=4, reference_episodes=32, chunk=4),
    }
    assert {k: v for k, v in PROFILES.items() if k in old} == old
    assert PROFILES["two_arm"].tasks == ("SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0")
    for name, cfg in old.items():
        assert load_stress_config(name) == cfg
        assert all(isinstance(getattr(cfg, k), tuple) for k in ("tasks", "faults"))


def test_stress_config_path_and_its_errors(tmp_path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('adversaries = ["center"]\nfaults = ["none", "gain_1.5"]\nchunk = 1\n')
    cfg = load_stress_config(path)
    assert cfg.name == "mine" and cfg.adversaries == ("center",) and cfg.chunk == 1
    assert cfg.faults == ("none", "gain_1.5") and cfg.tasks == PROFILES["quick"].tasks
    bad = [
        ("episode = 2\n", "unknown stress profile key 'episode'; did you mean 'episodes'"),
        ('episodes = "2"\n', "episodes must be an integer"),
        ("chunk = 0\n", "chunk"),
        ('faults = "none"\n', "faults must be a list of names"),
        ('faults = ["nope"]\n', "faults: unknown \\['nope'\\]"),
        ("name = 3\n", "name must be a non-empty string"),
        ("expert_episodes = 1\nreference_episodes = 2\n", "must not exceed"),
        ("", "is empty"),
        ("chunk = [", "not valid TOML"),
    ]
    for text, match in bad:
        path.write_text(text)
        with pytest.raises(ValueError, match=match) as info:
            load_stress_config(path)
        assert str(path) in str(info.value)
    with pytest.raises(ValueError, match="does not exist"):
        load_stress_config(tmp_path / "missing.toml")


def test_stress_command_takes_a_config(tmp_path) -> None:
    from ssp_gym.cli import main

    path = tmp_path / "tiny.toml"
    path.write_text('name = "tiny"\ntasks = ["SSP/NeedleReach-v0"]\nshapes = ["sphere"]\n'
                    'adversaries = ["center"]\nfaults = ["none"]\n')
    out = tmp_path / "out"
    # no unit computed: the report of an empty run (PARTIAL, so exit status 1)
    assert main(["stress", "--config", str(path), "--out", str(out), "--max-units", "0",
                 "--no-progress"]) == 1
    assert json.loads((out / "profile.json").read_text())["name"] == "tiny"
    with pytest.raises(SystemExit):
        main(["stress", "--profile", "quick", "--config", str(path)])  # one or the other


def test_profiles_are_read_from_a_zipped_package(tmp_path) -> None:
    """importlib.resources, not the file system: the profiles load from a zip import."""
    archive = tmp_path / "ssp_gym.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for p in PACKAGE.rglob("*"):
            if p.is_file() and "__pycache__" not in p.parts:
                zf.write(p, p.relative_to(PACKAGE.parent).as_posix())
    code = (f"import sys; sys.path.insert(0, {str(archive)!r}); import ssp_gym; "
            f"assert ssp_gym.__file__.startswith({str(archive)!r}), ssp_gym.__file__; "
            "from ssp_gym.benchmark.grid.config import load_config, profile_names; "
            "from ssp_gym.benchmark.stress import PROFILES; "
            "print(load_config('quick').rollouts, len(profile_names()), sorted(PROFILES))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    want = f"5 {len(profile_names())} ['full', 'quick', 'two_arm']"
    assert done.stdout.strip().splitlines()[-1] == want
