"""The benchmark grid on the two-arm tasks: bare and SSP rows (the spatial filter over both arms)
for every method end to end; random zones refused with a clear message."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from ssp_gym.benchmark import BenchmarkConfig, cell_specs, load_config, run_benchmark
from ssp_gym.benchmark.grid.config import ALL_TASKS, PAPER_TASKS
from ssp_gym.envs.registration import TASKS, task_entry

METHODS = ["clf", "dp", "dex", "bc", "expert", "adversary"]


def _tiny(**changes: object) -> BenchmarkConfig:
    base = dict(name="two-arm-tiny", tasks=["NeedleRegrasp"], zones=["sphere"],
                policies=METHODS, pretrained=[], safety=[False], seeds=[0], rollouts=1,
                demos=2, budgets={"dp": 20, "dex": 200, "bc": 20}, paths={"enabled": False},
                workers=1)
    base.update(changes)
    return dataclasses.replace(load_config("quick"), **base)


@pytest.mark.slow
def test_one_bare_and_one_ssp_two_arm_cell_per_method(tmp_path) -> None:
    run_benchmark(_tiny(safety=[False, True]), tmp_path, progress=False)
    rows = json.loads((tmp_path / "summary.json").read_text())
    ssp_rows = {r["method"]: r for r in rows if r["safety"]}
    summary = {r["method"]: r for r in rows if not r["safety"]}
    assert set(summary) == {"CLF", "DP", "DEX", "BC", "Expert", "Adversary"}
    assert len(ssp_rows) == len(summary)
    for row in ssp_rows.values():  # the filter over both arms: nothing collides
        assert row["collision"] == 0.0, row
    assert ssp_rows[next(m for m in ssp_rows if "Expert" in m)]["success"] == 1.0
    for row in summary.values():
        assert row["task"] == "NeedleRegrasp" and not row["safety"]
        assert math.isnan(row["sdot_error"]) and math.isnan(row["s_error"])  # no model
        assert 0.0 <= row["success"] <= 1.0
    # the zone sits on the handover route: the zone-unaware expert and CLF hit it and succeed
    assert summary["Expert"]["success"] == 1.0 and summary["Expert"]["collision"] == 1.0
    assert summary["CLF"]["success"] == 1.0 and summary["CLF"]["collision"] == 1.0
    assert summary["Adversary"]["collision"] == 1.0
    md = (tmp_path / "results.md").read_text()
    assert "| Sphere | NeedleRegrasp | DEX |" in md and "NeedleRegrasp: two arms" in md
    unit = json.loads(next((tmp_path / "cells").glob("*dp*.json")).read_text())
    assert unit["rows"][0]["steps"] == 100


def test_the_task_table_is_the_one_source() -> None:
    assert ALL_TASKS == {t.name: t.env_id for t in TASKS if t.benchmark}
    assert set(ALL_TASKS) == set(PAPER_TASKS) | {"NeedleRegrasp", "BiPegTransfer"}
    assert BenchmarkConfig().tasks == list(PAPER_TASKS)
    assert task_entry("SSP/BiPegTransfer-v0").n_arms == 2 and task_entry("NeedlePick").n_arms == 1
    with pytest.raises(ValueError, match="unknown SSP task"):
        task_entry("Suturing")


def test_two_arm_ssp_rows_are_spatial_and_random_zones_refused() -> None:
    cfg = _tiny(tasks=["NeedlePick", "BiPegTransfer"], safety=[False, True],
                constraints=["spatial", "behavioural", "joint"])
    cells = cell_specs(cfg)
    ssp = [c for c in cells if c["safety"]]
    bare = {(c["task"], c["algo"]) for c in cells if not c["safety"]}
    kinds = {t: sorted(c["constraints"] for c in ssp if c["task"] == t and c["algo"] == "dex")
             for t in ("SSP/NeedlePick-v0", "SSP/BiPegTransfer-v0")}
    assert kinds["SSP/NeedlePick-v0"] == ["behavioural", "joint", "spatial"]
    assert kinds["SSP/BiPegTransfer-v0"] == ["spatial"]  # one row: the tube measures one tool
    assert not any("task_space" in c for c in ssp if c["task"] == "SSP/BiPegTransfer-v0")
    assert {t for t, _ in bare} == {"SSP/NeedlePick-v0", "SSP/BiPegTransfer-v0"}
    assert len(bare) == 2 * len(METHODS)
    with pytest.raises(ValueError, match="random zones are drawn along one tool"):
        _tiny(zones=["random"])
    cfg = _tiny(tasks=["BiPegTransfer", "NeedleRegrasp"], zones=["cylinder", "sphere", "none"])
    assert cfg.tasks == ["BiPegTransfer", "NeedleRegrasp"]


def test_a_task_the_layer_does_not_cover_has_bare_rows_only(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import ssp_gym.benchmark.grid.tasks as tasks

    off = dataclasses.replace(task_entry("NeedleRegrasp"), safety_layer=False)
    monkeypatch.setattr(tasks, "task_entry",
                        lambda t: off if t in ("NeedleRegrasp", off.env_id) else task_entry(t))
    cells = cell_specs(_tiny(safety=[False, True]))
    assert not any(c["safety"] for c in cells) and len(cells) == len(METHODS)
    assert "bare rows only" in tasks.uncovered_note([off.env_id])
    assert "would have no rows at all" in tasks.grid_problem(["NeedleRegrasp"], ["sphere"],
                                                             [True])
