"""The benchmark grid on the two-arm tasks: bare rows for every method end to end; SSP rows and
random zones refused with a clear message until the safety layer covers two arms."""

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
def test_one_bare_two_arm_cell_per_method(tmp_path) -> None:
    run_benchmark(_tiny(), tmp_path, progress=False)
    summary = {r["method"]: r for r in json.loads((tmp_path / "summary.json").read_text())}
    assert set(summary) == {"CLF", "DP", "DEX", "BC", "Expert", "Adversary"}
    for row in summary.values():
        assert row["task"] == "NeedleRegrasp" and not row["safety"]
        assert math.isnan(row["sdot_error"]) and math.isnan(row["s_error"])  # no model
        assert 0.0 <= row["success"] <= 1.0
    # the zone sits on the handover route: the zone-unaware expert and CLF hit it and succeed
    assert summary["Expert"]["success"] == 1.0 and summary["Expert"]["collision"] == 1.0
    assert summary["CLF"]["success"] == 1.0 and summary["CLF"]["collision"] == 1.0
    assert summary["Adversary"]["collision"] == 1.0
    md = (tmp_path / "results.md").read_text()
    assert "| Sphere | NeedleRegrasp | DEX |" in md and "NeedleRegrasp: bare rows only" in md
    unit = json.loads(next((tmp_path / "cells").glob("*dp*.json")).read_text())
    assert unit["rows"][0]["steps"] == 100


def test_the_task_table_is_the_one_source() -> None:
    assert ALL_TASKS == {t.name: t.env_id for t in TASKS if t.benchmark}
    assert set(ALL_TASKS) == set(PAPER_TASKS) | {"NeedleRegrasp", "BiPegTransfer"}
    assert BenchmarkConfig().tasks == list(PAPER_TASKS)
    assert task_entry("SSP/BiPegTransfer-v0").n_arms == 2 and task_entry("NeedlePick").n_arms == 1
    with pytest.raises(ValueError, match="unknown SSP task"):
        task_entry("Suturing")


def test_two_arm_ssp_rows_are_left_out_and_random_zones_refused() -> None:
    cfg = _tiny(tasks=["NeedlePick", "BiPegTransfer"], safety=[False, True])
    cells = cell_specs(cfg)
    ssp = {(c["task"], c["algo"]) for c in cells if c["safety"]}
    bare = {(c["task"], c["algo"]) for c in cells if not c["safety"]}
    assert {t for t, _ in ssp} == {"SSP/NeedlePick-v0"}  # until the switch is turned on
    assert {t for t, _ in bare} == {"SSP/NeedlePick-v0", "SSP/BiPegTransfer-v0"}
    assert len(bare) == 2 * len(METHODS)
    with pytest.raises(ValueError, match="would have no rows at all"):
        _tiny(tasks=["NeedlePick", "BiPegTransfer"], safety=[True])
    with pytest.raises(ValueError, match="random zones are drawn along one tool"):
        _tiny(zones=["random"])
    cfg = _tiny(tasks=["BiPegTransfer", "NeedleRegrasp"], zones=["cylinder", "sphere", "none"])
    assert cfg.tasks == ["BiPegTransfer", "NeedleRegrasp"]


def test_turning_the_switch_on_gives_the_ssp_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    import ssp_gym.benchmark.grid.tasks as tasks

    covered = dataclasses.replace(task_entry("NeedleRegrasp"), safety_layer=True)
    monkeypatch.setattr(tasks, "task_entry",
                        lambda t: covered if t in ("NeedleRegrasp", covered.env_id)
                        else task_entry(t))
    cells = cell_specs(_tiny(safety=[False, True]))
    assert sum(c["safety"] for c in cells) == sum(not c["safety"] for c in cells) == len(METHODS)
