"""The behavioural tube in the world frame and in the task frame, at 100 and 1000 demonstrations.

Runs the grid of ``benchmarks/tube_frames.toml`` (SSP-CLF and the shipped SSP-DP and SSP-DEX
under the joint QP, every task and default zone shape) once per ``[task_space]`` variant, frame
``"absolute"`` or ``"task"`` times 100 or 1000 scripted demonstrations, all into one output
directory (each cell's file is keyed by its settings, and both frames read the same
demonstration datasets), then writes ``tube_frames.json`` there: per variant and policy the
success, success without violation, collision rate and fraction of relaxed steps over all
cells, and every cell's numbers.

    python benchmarks/tube_frames.py --out benchmarks/tube_frames_run
    python benchmarks/write_results.py RUN --tube-frames benchmarks/tube_frames_run

An interrupted run resumes (finished cells are kept).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path
from typing import Any

from ssp_gym.benchmark.config import BenchmarkConfig, load_config
from ssp_gym.benchmark.report import rollout_rows, summarise
from ssp_gym.benchmark.runner import cached_cells, run_benchmark

HERE = Path(__file__).resolve().parent
#: The ``[task_space]`` variants, in the order of the table.
FRAMES = ("absolute", "task")
DEMOS = (100, 1000)
#: What each variant reports, averaged over its cells.
FIELDS = ("success", "success_no_violation", "collision", "relaxed")


def variant(base: BenchmarkConfig, frame: str, demos: int) -> BenchmarkConfig:
    """``base`` with the behavioural tube in ``frame`` around ``demos`` demonstrations."""
    cfg = copy.deepcopy(base)
    cfg.task_space = {**cfg.task_space, "frame": frame, "demos": demos}
    return cfg


def summary(base: BenchmarkConfig, out: Path) -> dict[str, Any]:
    """The per-variant, per-policy means and the per-cell rows of a finished run."""
    rows, cells = [], []
    for frame in FRAMES:
        for demos in DEMOS:
            cfg = variant(base, frame, demos)
            done, missing = cached_cells(cfg, out)
            if missing:
                raise SystemExit(f"{out} lacks {len(missing)} cells of frame={frame} "
                                 f"demos={demos} (e.g. {missing[0]}): run this script again")
            per_cell = summarise(rollout_rows(done))
            for algo in cfg.policies:
                mine = [r for r in per_cell if r["algo"] == algo]
                rows.append({"frame": frame, "demos": demos, "algo": algo,
                             "method": mine[0]["method"], "cells": len(mine),
                             "episodes": sum(r["rollouts"] for r in mine),
                             **{k: statistics.fmean(r[k] for r in mine) for k in FIELDS}})
            cells += [{"frame": frame, "demos": demos,
                       **{k: r[k] for k in ("zone", "task", "algo", "method", "rollouts",
                                            *FIELDS)}} for r in per_cell]
    return {"profile": base.name, "tasks": base.tasks, "zones": base.zones,
            "seeds": base.seeds, "rollouts": base.rollouts,
            "radius": base.task_space_settings["radius"], "rows": rows, "cells": cells}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=HERE / "tube_frames_run")
    parser.add_argument("--config", default=str(HERE / "tube_frames.toml"))
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    base = load_config(args.config)
    t0 = time.perf_counter()
    for frame in FRAMES:
        for demos in DEMOS:
            print(f"frame={frame} demos={demos}", flush=True)
            run_benchmark(variant(base, frame, demos), args.out, workers=args.workers,
                          report=False, progress=False)
    result = summary(base, args.out)
    result["wall_seconds"] = round(time.perf_counter() - t0)
    (args.out / "tube_frames.json").write_text(json.dumps(result, indent=1))
    print("| Tube | Policy | Demos | Success | Success w/o violation | Collision | Relaxed |")
    print("|---|---|--:|--:|--:|--:|--:|")
    for r in result["rows"]:
        print(f"| {r['frame']} | {r['method']} | {r['demos']} | {r['success']:.2f} | "
              f"{r['success_no_violation']:.2f} | {r['collision']:.2f} | {r['relaxed']:.3f} |")
    print(f"wrote {args.out / 'tube_frames.json'}")


if __name__ == "__main__":
    main()
