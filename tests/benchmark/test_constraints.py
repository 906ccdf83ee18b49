"""The constraints axis of the benchmark: spatial only, behavioural only, and the joint QP."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.benchmark import BenchmarkConfig, load_config, run_benchmark
from ssp_gym.benchmark.grid.config import CONSTRAINTS, TASK_SPACE_DEFAULTS
from ssp_gym.benchmark.grid.report import constraints_table, method_name, summarise
from ssp_gym.benchmark.grid.rollout import (
    barrier_dataset_id,
    barrier_demonstrations,
    safety_stack,
)
from ssp_gym.benchmark.grid.runner import BARRIER_DEMOS, cell_specs
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper

TASK = "SSP/NeedleReach-v0"


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("barrier-demos"))


def _layers(env: gym.Env) -> list[gym.Wrapper]:
    out = []
    while isinstance(env, gym.Wrapper):
        out.append(env)
        env = env.env
    return out


def test_barrier_demonstrations_are_deterministic_and_cached(demo_root, tmp_path) -> None:
    first = barrier_demonstrations(TASK, 2, demo_root)
    assert len(first) == 2
    assert barrier_demonstrations(TASK, 2, demo_root) is first  # read once per process
    other = barrier_demonstrations(TASK, 2, str(tmp_path))  # collected again elsewhere
    assert other is not first
    for a, b in zip(first, other):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert (tmp_path / barrier_dataset_id(TASK, 2)).is_dir()
    assert barrier_dataset_id(TASK, 2) != barrier_dataset_id(TASK, 3)
    with pytest.raises(ValueError, match="episodes must be an integer"):
        barrier_demonstrations(TASK, 0, demo_root)


@pytest.mark.parametrize("constraints", CONSTRAINTS)
def test_safety_stack_solves_one_qp_with_the_right_rows(constraints, demo_root) -> None:
    demos = list(barrier_demonstrations(TASK, 2, demo_root))
    env = safety_stack(gym.make(TASK, nogo="sphere"), constraints, {"gamma": 8.0},
                       {"radius": 2.0, "demos": 2}, demos)
    layers = [w for w in _layers(env) if isinstance(w, (SafetyFilterWrapper, TaskSpaceWrapper))]
    assert layers[0] is env and env.is_leader
    assert all(not w.is_leader for w in layers[1:])  # the outer layer solves for the group
    kinds = {"spatial": [SafetyFilterWrapper], "behavioural": [TaskSpaceWrapper],
             "joint": [SafetyFilterWrapper, TaskSpaceWrapper]}[constraints]
    assert [type(w) for w in layers] == kinds
    obs, _ = env.reset(seed=3)
    filt = env.safety_filter
    assert filt.gamma == 8.0
    assert filt.n_behavioural == (0 if constraints == "spatial" else 1)
    # alone, the behavioural layer's spatial rows are its model's domain: the yaw clip's two
    yaw_rows = [b for b in filt.barriers if b.state_indices == (5,)]
    assert len(yaw_rows) == (0 if constraints == "spatial" else 2)
    assert (filt.n_spatial > 2) == (constraints != "behavioural")
    _, _, _, _, info = env.step(np.zeros(5, dtype=np.float32))
    safety = info["safety"]
    assert len(safety["barrier_values"]) == filt.n_spatial + filt.n_behavioural
    assert len(safety["slack"]) == filt.n_behavioural
    assert np.isfinite(safety["barrier_values"]).all()
    if constraints != "spatial":  # the behavioural row is the tube around the demonstrations
        bt = filt.barriers[-1]
        assert bt.behavioural and bt.radius == 2.0
        assert safety["barrier_values"][-1] == pytest.approx(bt.value(env.plant.state(obs)))
    env.close()
    with pytest.raises(ValueError, match="constraints must be one of"):
        safety_stack(gym.make(TASK), "both")


def test_cells_have_one_ssp_row_per_constraint_set() -> None:
    cfg = BenchmarkConfig(tasks=["NeedleReach"], zones=["sphere"], policies=["clf"],
                          seeds=[0], constraints=["spatial", "behavioural", "joint"],
                          task_space={"radius": 1.5}, paths={"enabled": False})
    cells = cell_specs(cfg)
    assert [(c["safety"], c.get("constraints")) for c in cells] == [
        (False, None), (True, "spatial"), (True, "behavioural"), (True, "joint")]
    for c in cells:
        assert ("task_space" in c) == (c.get("constraints") in ("behavioural", "joint"))
        if "task_space" in c:
            assert c["task_space"] == {**TASK_SPACE_DEFAULTS, "radius": 1.5}
    assert BenchmarkConfig().constraints == ["joint"]  # the paper's method by default
    for change, match in [({"constraints": ["both"]}, "unknown constraints"),
                          ({"constraints": []}, "non-empty"),
                          ({"task_space": {"radius": -1}}, "radius must be a positive"),
                          ({"task_space": {"demos": 0}}, "demos must be an integer"),
                          ({"task_space": {"scale": [1, 0]}}, "scale must be a list"),
                          ({"task_space": {"width": 1}}, "unknown \\[task_space\\]")]:
        with pytest.raises(ValueError, match=match):
            BenchmarkConfig.from_dict({"policies": ["clf"], **change})


def test_method_names_and_ablation_table() -> None:
    assert method_name("clf", True) == "SSP-CLF"  # the joint QP is the paper's SSP
    assert method_name("dp", True, "spatial") == "SSP-DP (spatial)"
    assert method_name("dp", True, "behavioural") == "SSP-DP (behavioural)"
    assert method_name("dp", False, "none") == "DP"
    base = {"task": "NeedlePick", "zone": "cylinder", "algo": "clf", "seed": 0, "rollout": 0}
    rows = []
    for kind, safety, succ, coll in [("none", False, 1.0, 1.0), ("spatial", True, 1.0, 0.0),
                                     ("behavioural", True, 0.0, 1.0), ("joint", True, 0.0, 0.0)]:
        rows.append(base | {"safety": safety, "constraints": kind, "success": succ,
                            "collision": coll, "success_no_violation": succ * (1 - coll),
                            "method": method_name("clf", safety, kind)})
    from ssp_gym.benchmark.grid.rollout import ROLLOUT_FIELDS

    rows = [{k: r.get(k, 0.0) for k in (*r, *ROLLOUT_FIELDS)} for r in rows]
    summary = summarise(rows)
    assert [r["constraints"] for r in summary] == ["none", "spatial", "behavioural", "joint"]
    table = constraints_table(summary)
    assert ("| Constraint | Task | Policy | Bare | Spatial only | Behavioural only | "
            "Joint (SSP) |") in table
    assert ("| Cylinder | NeedlePick | CLF | 1.00 / 0.00 / 1.00 | 1.00 / 1.00 / 0.00 | "
            "0.00 / 0.00 / 1.00 | 0.00 / 0.00 / 0.00 |") in table


@pytest.mark.slow
def test_runner_collects_the_barrier_demos_once_before_the_cells(tmp_path, monkeypatch) -> None:
    """Every behavioural / joint cell of a task reads one dataset, collected by the collect
    stage (not by a cell), and a rerun collects nothing."""
    import ssp_gym.data as data

    cfg = dataclasses.replace(
        load_config("quick"), tasks=["NeedleReach"], zones=["sphere", "cylinder"],
        policies=["clf"], pretrained=[], constraints=["spatial", "behavioural", "joint"],
        rollouts=1,
        task_space={"radius": 2.0, "demos": 3}, paths={"enabled": False}, workers=1)
    calls = []
    original = data.collect_demonstrations

    def counted(*args, **kw):
        calls.append(kw.get("dataset_id"))
        return original(*args, **kw)

    monkeypatch.setattr(data, "collect_demonstrations", counted)
    barrier_demonstrations.cache_clear()
    run = run_benchmark(cfg, tmp_path, progress=False)
    assert calls == [barrier_dataset_id("SSP/NeedleReach-v0", 3)]  # once, for 4 cells
    assert run.computed["collect"] == 1 and run.computed["evaluate"] == 8
    assert (tmp_path / BARRIER_DEMOS / calls[0]).is_dir()
    cells = [json.loads(p.read_text())["cell"] for p in (tmp_path / "cells").glob("*.json")]
    assert {c.get("constraints") for c in cells} == {None, "spatial", "behavioural", "joint"}
    for c in cells:
        if "task_space" in c:
            assert c["barrier_root"] == str((tmp_path / BARRIER_DEMOS).resolve())
    md = (tmp_path / "results.md").read_text()
    assert "## Spatial and behavioural constraints" in md
    summary = json.loads((tmp_path / "summary.json").read_text())
    joint = [r for r in summary if r["constraints"] == "joint"]
    spatial = [r for r in summary if r["constraints"] == "spatial"]
    assert joint and all(r["collision"] == 0.0 for r in joint + spatial)
    calls.clear()
    again = run_benchmark(cfg, tmp_path, progress=False)
    assert calls == [] and again.computed["evaluate"] == 0


def _write_results_module():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "write_results.py"
    spec = importlib.util.spec_from_file_location("write_results", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_results_section_reads_its_numbers_from_the_summary() -> None:
    wr = _write_results_module()
    cfg = BenchmarkConfig(tasks=["NeedlePick"], zones=["cylinder"], policies=["clf"],
                          seeds=[0], constraints=["spatial", "behavioural", "joint"],
                          task_space={"radius": 1.5, "demos": 40}, paths={"enabled": False})
    base = {"task": "NeedlePick", "zone": "cylinder", "algo": "clf", "seeds": 1, "rollouts": 5}
    summary = [base | {"safety": safety, "constraints": kind, "success": succ,
                       "success_no_violation": snv, "collision": coll, "relaxed": relaxed,
                       "method": method_name("clf", safety, kind)}
               for kind, safety, succ, snv, coll, relaxed in [
                   ("none", False, 1.0, 0.0, 1.0, 0.0), ("spatial", True, 1.0, 1.0, 0.0, 0.0),
                   ("behavioural", True, 0.6, 0.0, 1.0, 0.1),
                   ("joint", True, 0.4, 0.4, 0.0, 0.25)]]
    text = "\n".join(wr._constraints_section(cfg, summary, "ssp-gym benchmark --profile x"))
    assert "## Spatial and behavioural constraints" in text
    assert "`ssp-gym benchmark --profile x`" in text and "radius 1.5" in text
    assert "40 zone-free scripted demonstrations" in text
    assert constraints_table(summary).strip() in text
    assert "joint: success without violation 0.40 on average over its 1 rows, 0 rows" in text
    assert "relaxed on 0.25 of the steps" in text
    assert "SSP-CLF NeedlePick cylinder 1.00 -> 0.40" in text  # the cost, not hidden
    assert "collision rate 1.00 on average" in text  # behavioural alone does not keep out
    # one set of constraints only: no section
    assert wr._constraints_section(cfg, [r for r in summary if r["constraints"] in (
        "none", "joint")], "x") == []
