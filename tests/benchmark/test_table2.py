"""The paper's Table II: zone-free cells, the SB3 baselines in the grid, trainings reused from
another run (``--reuse``), and the table itself."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from ssp_gym.benchmark import benchmark_status, load_config, run_benchmark
from ssp_gym.benchmark.grid.paper import PAPER_MAIN, PAPER_TABLE2, PAPER_TABLE2_AGGREGATE
from ssp_gym.benchmark.grid.report import rollout_rows, table2, table2_means
from ssp_gym.benchmark.grid.runner import _train_units, cell_specs

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "write_results.py"


def _tiny(**changes):
    cfg = load_config("table2")
    base = dict(tasks=["NeedleReach"], policies=["clf", "bc", "sac"], seeds=[0], rollouts=2,
                demos=3, budgets={"bc": 20, "sac": 120}, workers=1,
                algo_kwargs={"sac": {"train_freq": 50, "gradient_steps": 20,
                                     "learning_starts": 50}})
    base.update(changes)
    return dataclasses.replace(cfg, **base)


def test_table2_profile_is_zone_free_and_the_full_profile_has_its_other_rows(tmp_path) -> None:
    t2, full = load_config("table2"), load_config("full")
    assert t2.zones == ["none"] and t2.safety == [False] and not t2.paths_enabled
    assert {"sac", "td3", "ddpg", "ppo", "bc"} == set(t2.policies)
    assert all(c["zone"] == "none" and not c["safety"] for c in cell_specs(t2))
    # the full profile's zone-free cells are bare only: Table II's CLF / DP / DEX rows
    cells = cell_specs(full)
    free = [c for c in cells if c["zone"] == "none"]
    assert len(free) == 4 * 3 * 3 and not any(c["safety"] for c in free)
    assert len(cells) - len(free) == 4 * 2 * 3 * 4 * 3  # zones x policies x layers x seeds
    # the random zones take the shipped DP and DEX; with --train (no pretrained) their units
    # have the full profile's keys, so --reuse finds them
    rz = load_config("random_zones")
    assert rz.pretrained == ["dp", "dex"] and not _train_units(rz, tmp_path)
    b = _train_units(full, tmp_path)
    shared = [k for k in b if k[1] in ("dp", "dex")]
    a = _train_units(dataclasses.replace(rz, pretrained=[]), tmp_path)
    assert len(shared) == 24 and all(a[k]["key"] == b[k]["key"] for k in shared)
    assert t2.algo_kwargs["sac"] == {"train_freq": 100, "gradient_steps": 40}
    from ssp_gym.benchmark import BenchmarkConfig

    for bad in ({"clf": {"x": 1}}, {"sac": 3}):
        with pytest.raises(ValueError, match="algo_kwargs"):
            BenchmarkConfig.from_dict({"policies": ["sac"], "algo_kwargs": bad})
    # a trained baseline without a budget gets the training default
    cfg = dataclasses.replace(t2, budgets={})
    assert cfg.budgets["sac"] == 100_000 and cfg.budgets["bc"] == 4_000


def test_the_paper_table2_ssp_rows_are_the_main_tables_zone_means() -> None:
    """What the Table II section rests on: the paper's SSP rows are the mean over the two zone
    shapes of its main table's success without violation (to its two decimals)."""
    for method in ("SSP-CLF", "SSP-DP", "SSP-DEX"):
        for task in ("NeedleReach", "GauzeRetrieve", "NeedlePick", "PegTransfer"):
            zones = [PAPER_MAIN[(z, task, method)]["success_no_violation"]
                     for z in ("cylinder", "sphere")]
            assert abs(sum(zones) / 2 - PAPER_TABLE2[(method, task)][0]) <= 0.0051
    assert PAPER_TABLE2[("BC", "PegTransfer")] == (0.56, 0.11)
    assert PAPER_TABLE2_AGGREGATE["DEX"] == (0.89, 0.03)


def _row(algo, task, zone, seed, success, safety=False, collision=0.0):
    return {"task": task, "zone": zone, "algo": algo, "safety": safety,
            "constraints": "joint" if safety else "none", "seed": seed,
            "success": success, "success_no_violation": success * (1 - collision)}


def test_table2_values() -> None:
    rows = [_row("bc", t, "none", s, v) for t in ("NeedleReach", "GauzeRetrieve", "NeedlePick",
                                                 "PegTransfer")
            for s, v in ((0, 1.0), (0, 0.0), (1, 1.0), (1, 1.0))]
    # an SSP row pools both zone shapes per seed, success *without* violation
    rows += [_row("dex", "NeedlePick", "cylinder", 0, 1.0, True),
             _row("dex", "NeedlePick", "sphere", 0, 1.0, True, collision=1.0),
             _row("dex", "NeedlePick", "cylinder", 1, 1.0, True),
             _row("dex", "NeedlePick", "sphere", 1, 1.0, True)]
    # rows that do not belong in Table II: a bare row with zones, a spatial-only SSP row
    rows += [_row("bc", "NeedleReach", "sphere", 0, 0.0),
             dict(_row("clf", "NeedleReach", "sphere", 0, 0.0, True), constraints="spatial")]
    md = table2(rows)
    lines = {line.split(" | ")[0].lstrip("| "): line for line in md.splitlines()[2:]}
    # BC: per seed 0.5 and 1.0 -> 0.75 +- 0.25, next to the paper's 1.00 / 0.07 / 0.21 / 0.56
    assert lines["BC"] == ("| BC | 0.75 ± 0.25 (paper 1.00) | 0.75 ± 0.25 (paper 0.07) | "
                           "0.75 ± 0.25 (paper 0.21) | 0.75 ± 0.25 (paper 0.56) | 0.75 | 0.40 | "
                           "2 × 2 |")
    # SSP-DEX: seed 0 pools 1 + 0 -> 0.5, seed 1 -> 1.0; tasks without rows read "-"
    assert "| 0.75 ± 0.25 (paper 0.74) |" in lines["SSP-DEX"]
    assert lines["SSP-DEX"].startswith("| SSP-DEX | - (paper 1.00) |")
    assert "SSP-CLF" not in lines and "CLF" not in lines and "DEX" not in lines
    assert "SQIL (paper only)" in lines and "AWAC (paper only)" in lines
    # the same numbers as data, and the findings paragraph of RESULTS.md read off them
    means = table2_means(rows)
    assert means["BC"] == {t: 0.75 for t in ("NeedleReach", "GauzeRetrieve", "NeedlePick",
                                             "PegTransfer")}
    assert means["SSP-DEX"] == {"NeedlePick": 0.75} and set(means) == {"BC", "SSP-DEX"}
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        from write_results import _table2_findings
    finally:
        sys.path.remove(str(SCRIPT.parent))
    text = _table2_findings(rows + [_row("sac", "NeedleReach", "none", 0, 1.0),
                                    _row("sac", "PegTransfer", "none", 0, 0.0)])
    assert "at least 0.75 of the episodes of every task" in text
    assert "budget: SAC+HER NeedleReach." in text
    # BC 0.75 against the paper's 1.00 / 0.07 / 0.21 / 0.56: below on NeedleReach only
    assert "BC: at least the paper's on 3 of 4 tasks (below: NeedleReach 0.75 < 1.00)." in text
    assert "SSP-DEX: at least the paper's on 1 of 1 tasks." in text


@pytest.mark.slow
def test_zone_free_grid_trains_the_baselines_and_reuse_copies_them(tmp_path, capsys) -> None:
    first = run_benchmark(_tiny(), tmp_path / "a", progress=False)
    assert first.computed["train"] == 2  # bc and sac
    # [algo_kwargs] reach the algorithm (and its training's key)
    sac_dir = tmp_path / "a" / "policies" / "sac-NeedleReach-s0"
    assert json.loads((sac_dir / "summary.json").read_text())["algo_kwargs"] == {
        "train_freq": 50, "gradient_steps": 20, "learning_starts": 50}
    assert json.loads((sac_dir / "unit.json").read_text())["key"] != _train_units(
        dataclasses.replace(_tiny(), algo_kwargs={}), tmp_path)[
        ("SSP/NeedleReach-v0", "sac", 0)]["key"]
    rows = rollout_rows(first.cells)
    assert {r["method"] for r in rows} == {"CLF", "BC", "SAC+HER"}
    assert all(r["zone"] == "none" and r["collision"] == 0.0 and math.isinf(r["safe_margin_mm"])
               for r in rows)
    md = (tmp_path / "a" / "results.md").read_text()
    assert "## Table II" in md and "| SAC+HER |" in md and "(paper 1.00)" in md
    # a second profile's run takes the finished trainings instead of repeating them
    st = benchmark_status(_tiny(), tmp_path / "b", reuse=[tmp_path / "a"])
    assert {r["state"] for r in st["train"]} == {f"done in {tmp_path / 'a'}"}
    assert st["cells"]["waiting"] == 0
    second = run_benchmark(_tiny(), tmp_path / "b", progress=False, reuse=[tmp_path / "a"])
    assert second.computed["train"] == 0 and second.cached["adopted"] == 2
    assert (tmp_path / "b" / "policies" / "sac-NeedleReach-s0" / "policy.pt").is_file()
    assert ([r["success"] for r in rollout_rows(second.cells)]
            == [r["success"] for r in rows])
    # another budget is another training: not taken from the other run
    other = _tiny(budgets={"bc": 21, "sac": 120})
    third = run_benchmark(other, tmp_path / "c", progress=False, reuse=[tmp_path / "a"])
    assert third.cached["adopted"] == 1 and third.computed["train"] == 1
    # --no-train: evaluate what is trained, skip the rest
    lean = run_benchmark(other, tmp_path / "f", progress=False, train=False)
    assert lean.computed["train"] == 0 and lean.computed["skipped"] == 2  # bc and sac
    assert [r["method"] for r in rollout_rows(lean.cells)] == ["CLF", "CLF"]
    assert not (tmp_path / "f" / "policies" / "sac-NeedleReach-s0" / "policy.pt").exists()
    with pytest.raises(FileNotFoundError, match="no benchmark run there"):
        run_benchmark(_tiny(), tmp_path / "d", progress=False, reuse=[tmp_path / "nowhere"])
    # a run kept as its cell files alone (the policies deleted) resumes without training
    import shutil

    shutil.rmtree(tmp_path / "b" / "policies")
    st = benchmark_status(_tiny(), tmp_path / "b")
    assert {r["state"] for r in st["train"]} == {"not needed (its cells are done)"}
    again = run_benchmark(_tiny(), tmp_path / "b", progress=False)
    assert again.computed["train"] == 0 and again.computed["evaluate"] == 0
    assert [r["success"] for r in rollout_rows(again.cells)] == [r["success"] for r in rows]

    # write_results.py --table2: the baselines with the main run's zone-free and SSP rows
    main_cfg = dataclasses.replace(
        load_config("quick"), tasks=["NeedleReach"], zones=["sphere", "none"],
        policies=["clf"], pretrained=[], seeds=[0], rollouts=2, demos=3,
        paths={"enabled": False}, workers=1, constraints=["joint"],
        task_space={"radius": 2.0, "demos": 20})
    main_run = run_benchmark(main_cfg, tmp_path / "main", progress=False)
    assert len(main_run.cells) == 3  # sphere bare and SSP, zone-free bare
    assert "## Table II" in (tmp_path / "main" / "results.md").read_text()
    out = tmp_path / "RESULTS.md"
    subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "main"), "--out", str(out),
                    "--table2", str(tmp_path / "a")], check=True, capture_output=True)
    text = out.read_text()
    assert text.count("## Table II") == 1
    assert "NeedleReach, sphere: our best SSP row" in text and ", none:" not in text
    section = text[text.index("## Table II"):]
    main_rows = json.loads((tmp_path / "main" / "summary.json").read_text())
    ssp_clf = next(r for r in main_rows if r["method"] == "SSP-CLF")
    clf = next(r for r in main_rows if r["method"] == "CLF" and r["zone"] == "none")
    assert f"| SSP-CLF | {ssp_clf['success_no_violation']:.2f} ± 0.00 (paper 0.63) |" in section
    assert f"| CLF | {clf['success']:.2f} ± 0.00 |" in section
    assert "| SAC+HER |" in section and "| BC |" in section
    assert "train_freq = 50, gradient_steps = 20" in section
    assert "Unfinished" not in section
    # an unfinished Table II run is reported with what it lacks, not refused
    next((tmp_path / "a" / "cells").glob("sac-*.json")).unlink()
    subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "main"), "--out", str(out),
                    "--table2", str(tmp_path / "a")], check=True, capture_output=True)
    section = out.read_text()[out.read_text().index("## Table II"):]
    assert "**Unfinished: 2 of 3 cells** (missing seeds, by method and task: SAC+HER: " \
        "NeedleReach 1;" in section
    assert "| SAC+HER |" not in section and "| BC |" in section
