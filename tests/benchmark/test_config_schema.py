"""A benchmark TOML file is checked key by key, with the file and the key in the message."""

from __future__ import annotations

from pathlib import Path

import pytest

from ssp_gym.benchmark import BenchmarkConfig, load_config
from ssp_gym.benchmark.grid.config import (
    FILTER_KEYS,
    FILTER_SCHEMA,
    TASK_SPACE_DEFAULTS,
    TUBE_FRAMES,
    check_config_table,
)


@pytest.mark.parametrize(("toml", "match"), [
    ("budgets = 5", r"budgets must be a table"),
    ("workers = true", r"workers must be an integer >= 0, got True"),
    ("rollouts = 2.5", r"rollouts must be an integer >= 1"),
    ("seeds = [0, \"a\"]", r"seeds must be a list of integers >= 0"),
    ("safety = \"yes\"", r"safety must be a list of booleans"),
    ("tasks = \"NeedleReach\"", r"tasks must be a list of task names"),
    ("[filter]\ngamma = \"ten\"", r"\[filter\] gamma must be a positive number, got 'ten'"),
    ("[filter]\ngamma = 0", r"\[filter\] gamma must be a positive number"),
    ("[filter]\nmargin = -1.0", r"\[filter\] margin must be a number >= 0, got -1.0"),
    ("[filter]\nrobust = 1", r"\[filter\] robust must be true or false"),
    ("[filter]\ne_sdot = [0.1, -0.1]", r"\[filter\] e_sdot must be a number >= 0 or a list"),
    ("[filter]\nsolver = 3", r"\[filter\] solver must be a string"),
    ("[budgets]\ndp = \"many\"", r"budgets.dp must be an integer >= 1"),
    ("clf = 3", r"clf must be a table"),
    ("[recovery_demos]\ndex = 10", r"recovery_demos.dex: only the imitation learners"),
    ("[recovery_demos]\ndp = -1", r"recovery_demos.dp must be an integer >= 0"),
    ("[task_algo_kwargs.Suturing.dex]\nk = 5", r"task_algo_kwargs.Suturing must be a table"),
    ("[task_algo_kwargs]\nNeedlePick = 3", r"task_algo_kwargs.NeedlePick must be a table"),
    ("[task_algo_kwargs.NeedlePick.clf]\nk = 5",
     r"task_algo_kwargs.NeedlePick.clf must be a table of keyword arguments"),
    ("[task_algo_kwargs.NeedlePick]\ndex = 100",
     r"task_algo_kwargs.NeedlePick.dex must be a table of keyword arguments"),
    ("[task_space]\nframe = \"world\"",
     r"\[task_space\] frame must be one of \['task', 'absolute'\], got 'world'"),
])
def test_bad_key_names_the_file_and_the_key(tmp_path: Path, toml: str, match: str) -> None:
    path = tmp_path / "profile.toml"
    path.write_text(toml + "\n")
    with pytest.raises(ValueError, match=match) as exc:
        load_config(path)
    assert str(exc.value).startswith(f"{path}: ")


def test_good_filter_table_passes_and_reaches_the_config(tmp_path: Path) -> None:
    path = tmp_path / "ok.toml"
    path.write_text('policies = ["clf"]\n[filter]\ngamma = 12\nmargin = 0.002\n'
                    'e_sdot = [0.01, 0.01, 0.01]\nrobust = true\nsampled_data = "convex"\n')
    cfg = load_config(path)
    assert cfg.filter["gamma"] == 12 and cfg.filter["e_sdot"] == [0.01, 0.01, 0.01]


def test_every_filter_key_has_a_type() -> None:
    assert set(FILTER_SCHEMA) == FILTER_KEYS


def test_tube_defaults_are_the_wrappers() -> None:
    """The profiles' tube frames are the wrapper's, and what a profile does not set is the
    wrapper's default tube around the paper's 100 demonstrations."""
    from ssp_gym.wrappers.task_space import DEFAULT_DEMOS, DEFAULT_RADIUS, FRAMES

    assert TUBE_FRAMES == FRAMES
    assert TASK_SPACE_DEFAULTS == {"radius": DEFAULT_RADIUS, "demos": DEFAULT_DEMOS,
                                   "frame": FRAMES[0]}
    for name in ("quick", "full", "results", "random_zones"):
        assert load_config(name).task_space_settings == TASK_SPACE_DEFAULTS, name


def test_direct_construction_is_checked_too() -> None:
    with pytest.raises(ValueError, match="workers must be an integer"):
        BenchmarkConfig(workers=True)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\[filter\] margin"):
        BenchmarkConfig(filter={"margin": -1.0})
    with pytest.raises(ValueError, match="a benchmark config must be a table"):
        check_config_table([1, 2], "x.toml")


def test_recovery_demos_reach_the_dp_training_units(tmp_path: Path) -> None:
    from ssp_gym.benchmark.grid.runner import _train_units

    cfg = BenchmarkConfig(tasks=["NeedleReach"], zones=["sphere"], policies=["dp", "dex"],
                          seeds=[0], paths={"enabled": False})
    assert cfg.recovery_count("dp", "NeedleReach") == 100
    assert cfg.recovery_count("dp", "PegTransfer") == 0  # the per-task default
    assert cfg.recovery_count("dex", "NeedleReach") == 0
    units = _train_units(cfg, tmp_path)
    dp, dex = units[("SSP/NeedleReach-v0", "dp", 0)], units[("SSP/NeedleReach-v0", "dex", 0)]
    assert dp["recovery_demos"] == 100 and "recovery_demos" not in dex
    # a DP unit's key covers how its file acts on gripper events; other algorithms have none
    assert dp["gripper_entry"] == 4 and "gripper_entry" not in dex
    assert BenchmarkConfig(recovery_demos={"dp": 7}, paths={"enabled": False}).recovery_count(
        "dp", "PegTransfer") == 7
    none = BenchmarkConfig(tasks=["NeedleReach"], zones=["sphere"], policies=["dp"], seeds=[0],
                           paths={"enabled": False}, recovery_demos={"dp": 0})
    plain = _train_units(none, tmp_path)[("SSP/NeedleReach-v0", "dp", 0)]
    assert "recovery_demos" not in plain and plain["key"] != dp["key"]  # another training


def test_per_task_algo_kwargs_reach_only_that_tasks_trainings(tmp_path: Path) -> None:
    """``[task_algo_kwargs.<task>.<algo>]`` overrides ``[algo_kwargs.<algo>]`` for one task's
    trainings; the other tasks' units keep the keys they had without it (their cached
    trainings and cells stay valid)."""
    from ssp_gym.benchmark.grid.runner import _train_units

    base = dict(tasks=["NeedleReach", "NeedlePick"], zones=["sphere"], policies=["dex"],
                seeds=[0], paths={"enabled": False})
    plain = BenchmarkConfig(**base)
    cfg = BenchmarkConfig(**base, algo_kwargs={"dex": {"k": 5, "updates_per_episode": 40}},
                          task_algo_kwargs={"NeedlePick": {"dex": {"updates_per_episode": 100}}})
    assert cfg.algo_kwargs_for("dex", "NeedlePick") == {"k": 5, "updates_per_episode": 100}
    assert cfg.algo_kwargs_for("dex", "NeedleReach") == {"k": 5, "updates_per_episode": 40}
    assert plain.algo_kwargs_for("dex", "NeedlePick") == {}
    assert cfg.training_kwargs_note() == ("dex: k = 5, updates_per_episode = 40; dex on "
                                          "NeedlePick: updates_per_episode = 100")
    only = BenchmarkConfig(**base,
                           task_algo_kwargs={"NeedlePick": {"dex": {"updates_per_episode": 100}}})
    a, b = _train_units(plain, tmp_path), _train_units(only, tmp_path)
    reach, pick = ("SSP/NeedleReach-v0", "dex", 0), ("SSP/NeedlePick-v0", "dex", 0)
    assert a[reach] == b[reach] and "algo_kwargs" not in b[reach]
    assert b[pick]["algo_kwargs"] == {"updates_per_episode": 100}
    assert a[pick]["key"] != b[pick]["key"]
    # the run's results.md says what the trainings got
    from ssp_gym.benchmark.grid.report import write_report

    (tmp_path / "run").mkdir()
    (tmp_path / "plain").mkdir()
    md = write_report([], tmp_path / "run", cfg)["markdown"].read_text()
    assert "(training keywords: dex: k = 5, updates_per_episode = 40; dex on NeedlePick: " \
           "updates_per_episode = 100)" in md
    assert "training keywords" not in write_report([], tmp_path / "plain", plain)[
        "markdown"].read_text()
    # a task outside the grid is not reported
    assert BenchmarkConfig(**{**base, "tasks": ["NeedleReach"]}, task_algo_kwargs={
        "NeedlePick": {"dex": {"updates_per_episode": 100}}}).training_kwargs_note() == ""


def test_the_full_profile_trains_needlepick_dex_at_100_updates_per_episode(tmp_path: Path) -> None:
    """What RESULTS.md's NeedlePick DEX rows were trained with (docs/performance.md), and the
    random-zones profile's ``--train`` units keep the full profile's keys."""
    from ssp_gym.benchmark.grid.runner import _train_units

    full, rz = load_config("full"), load_config("random_zones")
    assert full.algo_kwargs_for("dex", "NeedlePick") == {"updates_per_episode": 100}
    for task in ("NeedleReach", "GauzeRetrieve", "PegTransfer"):
        assert full.algo_kwargs_for("dex", task) == {}
    assert rz.task_algo_kwargs == full.task_algo_kwargs
    import dataclasses

    a = _train_units(full, tmp_path)
    b = _train_units(dataclasses.replace(rz, pretrained=[]), tmp_path)
    assert all(a[k]["key"] == b[k]["key"] for k in b)
