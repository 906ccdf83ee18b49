"""The benchmark runner end to end on a tiny grid: metrics, resume, Markdown round trip, Ray."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import pytest

from ssp_gym.benchmark import BenchmarkConfig, benchmark_status, load_config, run_benchmark
from ssp_gym.benchmark.grid.config import PAPER_TASKS, profile_names
from ssp_gym.benchmark.grid.report import METRICS, main_table, parse_main_table
from ssp_gym.benchmark.grid.rollout import ROLLOUT_FIELDS


def tiny(**changes) -> BenchmarkConfig:
    """The quick profile cut down to one task and zone, a trained DP, the CLF follower and the
    adversary (the grid's sanity check: it must collide bare and never under the filter)."""
    cfg = load_config("quick")
    base = dict(tasks=["NeedleReach"], zones=["sphere"], policies=["clf", "dp", "adversary"],
                pretrained=[],
                seeds=[0], rollouts=2, demos=4, budgets={"dp": 20, "dex": 10},
                paths={"enabled": False}, workers=1, constraints=["joint"],
                task_space={"radius": 2.0, "demos": 20})
    base.update(changes)
    return dataclasses.replace(cfg, **base)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    return run_benchmark(tiny(paths=TINY_PATHS), out, progress=False)


#: The path-following experiment and both ablations at their smallest.
TINY_PATHS = {"enabled": True, "paths": ["circular"], "episodes": 1, "betas": [15.0],
              "gammas": [10.0], "ablation_episodes": 1}


def _summary(out: Path) -> dict[str, dict]:
    return {r["method"]: r for r in json.loads((out / "summary.json").read_text())}


@pytest.mark.slow
def test_every_metric_is_sane(tiny_run) -> None:
    out = tiny_run.out
    with (out / "rollouts.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 * 2 * 2  # 3 policies x bare/ssp x 2 rollouts
    for row in rows:
        for key in ("success", "collision", "success_no_violation", "interventions"):
            assert 0.0 <= float(row[key]) <= 1.0, (key, row)
        for key in ROLLOUT_FIELDS:
            assert math.isfinite(float(row[key])), (key, row)
        assert float(row["inference_ms"]) > 0
        assert float(row["sdot_error"]) >= float(row["sdot_error_mean"]) >= 0  # max >= mean
        assert float(row["s_error"]) >= float(row["s_error_mean"]) >= 0
        assert int(row["steps"]) == 100
        if row["safety"] == "False":
            assert float(row["filter_ms"]) == 0.0
            assert float(row["interventions"]) == 0.0
    s = _summary(out)
    assert set(s) == {"CLF", "DP", "Adversary", "SSP-CLF", "SSP-DP", "SSP-Adversary"}
    assert s["Adversary"]["collision"] == 1.0  # the unfiltered adversary collides...
    assert s["Adversary"]["safe_margin_mm"] < 0
    assert s["SSP-Adversary"]["collision"] == 0.0  # ...the filtered one never does
    assert s["SSP-Adversary"]["safe_margin_mm"] > 0
    assert s["SSP-Adversary"]["interventions"] > 0.5
    assert s["SSP-Adversary"]["filter_ms"] > 0
    assert s["SSP-CLF"]["collision"] == 0.0 and s["SSP-CLF"]["success_no_violation"] == 1.0
    assert s["CLF"]["success"] == 1.0  # the follower reaches the goal, through the zone
    for name in ("results.md", "collision_success.png", "trajectory.png", "summary.csv"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "policies" / "dp-NeedleReach-s0" / "policy.pt").is_file()
    md = (out / "results.md").read_text()
    assert "## Path following and gain ablations" in md and "paths/ablation.png" in md
    for name in ("paths.json", "paths.md", "path_trajectory.png", "ablation.png"):
        assert (out / "paths" / name).stat().st_size > 0, name


@pytest.mark.slow
def test_markdown_table_parses_back_into_the_csv_numbers(tiny_run) -> None:
    summary = json.loads((tiny_run.out / "summary.json").read_text())
    parsed = parse_main_table((tiny_run.out / "results.md").read_text())
    assert [(p["zone"], p["task"], p["method"]) for p in parsed] == [
        (r["zone"], r["task"], r["method"]) for r in summary]
    for p, r in zip(parsed, summary):
        for key, _, scale, decimals in METRICS:
            tol = 0.5 * 10.0 ** -decimals / scale + 1e-12
            assert abs(p[key] - r[key]) <= tol, (r["method"], key, p[key], r[key])
            assert abs(p[f"{key}_std"] - r[f"{key}_std"]) <= tol
    assert parse_main_table(main_table(summary)) == parsed
    with pytest.raises(ValueError, match="no main table"):
        parse_main_table("| a | b |\n|---|---|\n")


@pytest.mark.slow
def test_write_results_reports_the_bar_from_the_run(tiny_run, tmp_path) -> None:
    """``benchmarks/write_results.py`` (what regenerates RESULTS.md) reads the bar and the
    SSP-CLF failures from the run's own files."""
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "write_results.py"
    out = tmp_path / "RESULTS.md"
    summary = json.loads((tiny_run.out / "summary.json").read_text())  # the runner's
    # a cell file another profile left in the directory (another key) is not read
    ssp_cell = next(p for p in (tiny_run.out / "cells").glob("*-ssp-*.json"))
    foreign = json.loads(ssp_cell.read_text())
    foreign["key"] = "another-profile"
    foreign["rows"] = [dict(r, collision=1.0) for r in foreign["rows"]]
    foreign_file = ssp_cell.with_name(ssp_cell.name.rsplit("-", 1)[0] + "-0000000000.json")
    foreign_file.write_text(json.dumps(foreign))
    try:
        subprocess.run([sys.executable, str(script), str(tiny_run.out), "--out", str(out)],
                       check=True, capture_output=True)
    finally:
        foreign_file.unlink()
    text = out.read_text()
    ssp = [r for r in summary if r["safety"]]
    collided = sum(r["collision"] > 0 for r in ssp)
    assert f"SSP (joint QP) rows with a collision: **{collided} of {len(ssp)}**" in text
    with (tiny_run.out / "rollouts.csv").open(newline="") as fh:
        clf = [r for r in csv.DictReader(fh) if r["method"] == "SSP-CLF"]
    failed = sum(float(r["success_no_violation"]) < 1 for r in clf)
    assert f"without violation: {failed} of {len(clf)}" in text
    assert "## Main table" in text and (tmp_path / "figures" / "collision_success.png").is_file()
    # the budgets bullet: the run's own budget against the paper's, and the bare DP's success
    dp = next(r for r in summary if r["algo"] == "dp" and not r["safety"])
    assert ("The diffusion policy trained for 20 gradient steps per task and seed (0.001 of "
            "the paper's 20000; a training took") in text
    assert f"NeedleReach {dp['success']:.2f}" in text


@pytest.mark.slow
def test_write_results_refuses_an_unfinished_run(tiny_run, tmp_path) -> None:
    import shutil
    import subprocess
    import sys

    run = tmp_path / "run"
    shutil.copytree(tiny_run.out, run)
    next((run / "cells").glob("*.json")).unlink()
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "write_results.py"
    done = subprocess.run([sys.executable, str(script), str(run), "--out",
                           str(tmp_path / "R.md")], capture_output=True, text=True)
    assert done.returncode != 0 and "lacks 1 of 6 cells" in done.stderr
    assert not (tmp_path / "R.md").exists()


@pytest.mark.slow
def test_resume_skips_finished_cells(tiny_run) -> None:
    out = tiny_run.out
    again = run_benchmark(tiny(paths=TINY_PATHS), out, progress=False)
    assert again.computed["evaluate"] == 0 and again.computed["train"] == 0
    assert again.cached["evaluate"] == 6 and again.cached["train"] == 1
    assert again.cached["paths"] == 1 and "paths" not in again.computed
    # an interrupted sweep: one cell file missing and one half written -> only those rerun
    cells = sorted((out / "cells").glob("*.json"))
    cells[0].unlink()
    cells[1].write_text('{"cell": ')
    before = (out / "rollouts.csv").read_text()
    resumed = run_benchmark(tiny(), out, progress=False)
    assert resumed.computed["evaluate"] == 2 and resumed.cached["evaluate"] == 4
    assert _same_numbers(out / "rollouts.csv", before)
    # a changed setting reruns what depends on it: more rollouts -> every cell, no retraining
    more = run_benchmark(tiny(rollouts=3), out, progress=False)
    assert more.computed["evaluate"] == 6 and more.computed["train"] == 0


class _Cut(Exception):
    """Stands in for a session that ends right after a DEX unit saved its state."""


@pytest.mark.slow
def test_cut_off_dex_unit_continues_from_its_state(tmp_path, monkeypatch) -> None:
    from ssp_gym.benchmark.grid import runner
    from ssp_gym.policies import resume

    cfg = tiny(policies=["dex"], safety=[True], rollouts=1, budgets={"dp": 20, "dex": 250})
    monkeypatch.setattr(runner, "RESUME_EVERY", 100)
    original = resume.save_training_state
    saved = []

    def save_then_cut(model, path, **kw):
        original(model, path, **kw)
        saved.append(model.num_timesteps)
        raise _Cut

    monkeypatch.setattr(resume, "save_training_state", save_then_cut)
    with pytest.raises(_Cut):
        run_benchmark(cfg, tmp_path, progress=False)
    unit = tmp_path / "policies" / "dex-NeedleReach-s0"
    assert (unit / "resume.pt").is_file() and not (unit / "policy.pt").exists()
    status = benchmark_status(cfg, tmp_path)
    assert status["train"] == [{"unit": "dex-NeedleReach-s0", "steps": 250, "step": saved[0],
                                "state": "running or cut off"}]
    assert status["cells"] == {"done": 0, "todo": 0, "waiting": 1} and status["paths"] is None
    monkeypatch.setattr(resume, "save_training_state", original)
    run = run_benchmark(cfg, tmp_path, progress=False)
    assert run.computed["train"] == 1 and run.computed["evaluate"] == 1
    assert json.loads((unit / "summary.json").read_text())["resumed_at_step"] == saved[0]
    assert 100 <= saved[0] < 250 and not (unit / "resume.pt").exists()
    status = benchmark_status(cfg, tmp_path)
    assert status["train"][0]["state"] == "done"
    assert status["cells"] == {"done": 1, "todo": 0, "waiting": 0}


def _same_numbers(path: Path, before: str) -> bool:
    """Seeded rollouts give the same metrics (timings aside)."""
    skip = {"inference_ms", "policy_ms", "filter_ms"}
    a = list(csv.DictReader(path.read_text().splitlines()))
    b = list(csv.DictReader(before.splitlines()))
    return len(a) == len(b) and all(
        {k: v for k, v in x.items() if k not in skip} == {k: v for k, v in y.items()
                                                          if k not in skip}
        for x, y in zip(a, b))


@pytest.mark.slow
def test_parallel_local_backend_matches_serial(tmp_path) -> None:
    cfg = tiny(policies=["adversary"], rollouts=1)
    run = run_benchmark(dataclasses.replace(cfg, workers=2), tmp_path / "pool", progress=False)
    assert run.computed["evaluate"] == 2
    run_benchmark(cfg, tmp_path / "serial", progress=False)
    ours, serial = _summary(tmp_path / "pool"), _summary(tmp_path / "serial")
    for method in ("Adversary", "SSP-Adversary"):
        for key in ("success", "collision", "safe_margin_mm", "sdot_error"):
            assert ours[method][key] == pytest.approx(serial[method][key], abs=1e-9)


@pytest.mark.slow
def test_ray_backend_runs_a_tiny_grid(tmp_path) -> None:
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'ssp-gym[ray]')")
    cfg = tiny(policies=["adversary"], safety=[True], rollouts=1)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run = run_benchmark(cfg, tmp_path, backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert run.computed["evaluate"] == 1
    s = _summary(tmp_path)
    assert s["SSP-Adversary"]["collision"] == 0.0


def test_profiles_load_and_bad_configs_raise(tmp_path) -> None:
    quick, full = load_config("quick"), load_config("full")
    assert full.seeds == [0, 1, 2] and full.rollouts == 20 and full.demos == 100
    # the paper's four tasks (the two-arm tasks have bare rows only so far: a profile of theirs)
    assert set(full.tasks) == set(PAPER_TASKS) and set(quick.tasks) == set(PAPER_TASKS)
    assert full.budgets["dex"] == 100_000
    assert quick.pretrained == ["dp", "dex"] and full.pretrained == []  # quick trains nothing
    # every shipped profile loads, and the held-out CLF check uses no seed of the others
    profiles = {name: load_config(name) for name in profile_names()}
    assert {"quick", "full", "results", "clf_heldout", "clf_qp"} <= set(profiles)
    used = {s for name, c in profiles.items() if name != "clf_heldout" for s in c.seeds}
    assert not used & set(profiles["clf_heldout"].seeds)
    import inspect

    from ssp_gym.benchmark.grid.config import CLF_KEYS, FILTER_KEYS
    from ssp_gym.policies import CLFPolicy
    from ssp_gym.wrappers.options import FilterOptions

    # every [filter] / [clf] key the config accepts is a real option of the filter (the
    # wrapper's keywords) / keyword of the follower
    assert FILTER_KEYS <= set(FilterOptions.names())
    assert CLF_KEYS <= set(inspect.signature(CLFPolicy.__init__).parameters)
    bad = [
        ({"tasks": ["NeedleThread"]}, "unknown task"),
        ({"zones": ["cube"]}, "unknown zone"),
        ({"policies": ["trpo"]}, "unknown policy"),
        ({"seeds": []}, "non-empty"),
        ({"rollouts": 0}, "rollouts"),
        ({"safety": ["yes"]}, "booleans"),
        ({"budgets": {"dp": 0}}, "budgets.dp"),
        ({"filter": {"gama": 5}}, "unknown \\[filter\\]"),
        ({"clf": {"gain": 5}}, "unknown \\[clf\\]"),
        ({"clf": {"saturation": "box"}}, "bad \\[clf\\] table: saturation"),
        ({"clf": {"via_radius": -1.0}}, "bad \\[clf\\] table: via_radius"),
        ({"frobnicate": 1}, "unknown benchmark config key .frobnicate."),
    ]
    for change, match in bad:
        with pytest.raises(ValueError, match=match):
            BenchmarkConfig.from_dict({"policies": ["dp"], **change})
    with pytest.raises(ValueError, match="no benchmark profile"):
        load_config("nonexistent-profile")
    broken = tmp_path / "broken.toml"
    broken.write_text("tasks = [")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(broken)
    with pytest.raises(ValueError, match="backend"):
        run_benchmark(quick, tmp_path, backend="slurm")


def test_clf_table_reaches_the_follower_and_only_its_cells() -> None:
    """``[clf]`` keywords build the cells' CLF follower; without the table the cells (and so
    their cache keys) are what they were before the table existed."""
    from ssp_gym.benchmark.grid.rollout import load_bench_policy
    from ssp_gym.benchmark.grid.runner import cell_specs

    cfg = tiny(policies=["clf", "expert"], clf={"saturation": "qp", "via_radius": 0.001})
    cells = cell_specs(cfg)
    assert all(("clf" in c) == (c["algo"] == "clf") for c in cells)
    clf_cell = next(c for c in cells if c["algo"] == "clf")
    pol = load_bench_policy("clf", None, clf_cell["clf"])
    assert pol.saturation == "qp" and pol.via_radius == 0.001
    default = load_bench_policy("clf", None)
    assert default.saturation == "auto" and default.step_saturation == "clip"  # (one arm)
    assert not any("clf" in c for c in cell_specs(tiny(policies=["clf"])))


def test_command_line_runs_a_profile(tmp_path, capsys) -> None:
    from ssp_gym.cli import main

    profile = tmp_path / "mini.toml"
    profile.write_text('tasks = ["NeedlePick"]\nzones = ["cylinder"]\npolicies = ["adversary"]\n'
                       'safety = [true]\nconstraints = ["spatial"]\nseeds = [3]\nrollouts = 1\n'
                       'workers = 1\n[paths]\nenabled = false\n')
    assert main(["benchmark", "--config", str(profile), "--out", str(tmp_path / "out"),
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    table = parse_main_table(printed)
    assert [(r["task"], r["method"]) for r in table] == [("NeedlePick",
                                                          "SSP-Adversary (spatial)")]
    assert table[0]["collision"] == 0.0
    assert "computed: evaluate 1" in printed
    assert main(["benchmark", "--config", str(profile), "--out", str(tmp_path / "out"),
                 "--status"]) == 0
    assert "cells: 1 done, 0 to evaluate, 0 waiting" in capsys.readouterr().out
    assert main(["benchmark", "--config", str(profile), "--out", str(tmp_path / "new"),
                 "--status"]) == 0
    assert "cells: 0 done, 1 to evaluate" in capsys.readouterr().out
    assert not (tmp_path / "new").exists()  # --status runs and writes nothing
    with pytest.raises(SystemExit):
        main(["benchmark", "--profile", "quick", "--config", str(profile)])  # one or the other


def _nap(unit: dict) -> dict:
    import time

    time.sleep(unit["s"])
    return {"name": unit["name"]}


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_scheduler_fills_idle_workers_and_takes_units_while_running(workers) -> None:
    """A unit submitted while others run (a cell whose policy just finished training) is run;
    with two workers, short units pass a long one instead of waiting for it."""
    from ssp_gym.benchmark.grid.runner import _Scheduler

    sched = _Scheduler("local", workers, None)
    try:
        sched.submit("train", _nap, {"name": "long", "s": 3.0})
        sched.submit("train", _nap, {"name": "short", "s": 0.0})
        order = []
        for stage, unit, result in sched.finished():
            assert result["name"] == unit["name"]
            order.append((stage, unit["name"]))
            if unit["name"] == "short":
                sched.submit("evaluate", _nap, {"name": "its cell", "s": 0.0})
    finally:
        sched.close()
    expected = [("train", "short"), ("evaluate", "its cell"), ("train", "long")]
    if workers == 1:  # in this process, in submission order
        expected = [("train", "long"), ("train", "short"), ("evaluate", "its cell")]
    assert order == expected


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_scheduler_evaluates_a_trained_policys_cells_before_the_next_training(workers) -> None:
    """A free worker takes a waiting cell before a waiting training (a run stopped at any point
    keeps the cells of every policy it trained); within a stage, submission order."""
    from ssp_gym.benchmark.grid.runner import _Scheduler

    sched = _Scheduler("local", workers, None)
    try:
        sched.submit("train", _nap, {"name": "t1", "s": 3.0 if workers > 1 else 0.0})
        sched.submit("train", _nap, {"name": "t2", "s": 0.2})
        sched.submit("train", _nap, {"name": "t3", "s": 0.2})
        sched.submit("evaluate", _nap, {"name": "ready cell", "s": 0.0})
        order = []
        for _, unit, _ in sched.finished():
            order.append(unit["name"])
            if unit["name"] in ("t1", "t2"):
                sched.submit("evaluate", _nap, {"name": f"cell of {unit['name']}", "s": 0.0})
    finally:
        sched.close()
    if workers == 1:
        assert order == ["ready cell", "t1", "cell of t1", "t2", "cell of t2", "t3"]
    else:  # the cell first, t1 and t2 side by side; t2's cell passes t3; t1 ends last
        assert order == ["ready cell", "t2", "cell of t2", "t3", "t1", "cell of t1"]
