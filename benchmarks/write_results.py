"""Write ``benchmarks/RESULTS.md`` (and its figures in ``benchmarks/figures/``) from a finished
``ssp-gym benchmark`` run directory.

    ssp-gym benchmark --profile results --out runs/benchmark-results
    python benchmarks/write_results.py runs/benchmark-results

The tables are rebuilt from the run's cell files (``report.write_report``), so this always shows
exactly what the run measured; the verdict lines (collisions of the SSP rows, success without
violation against the paper's best SSP row per task and zone) are computed from the same
summary.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
from pathlib import Path

from ssp_gym.benchmark.config import BenchmarkConfig
from ssp_gym.benchmark.paper import best_ssp_success
from ssp_gym.benchmark.report import write_report

HERE = Path(__file__).resolve().parent


def _cells(run: Path) -> list[dict]:
    cells = []
    for path in sorted((run / "cells").glob("*.json")):
        data = json.loads(path.read_text())
        if "rows" in data:
            cells.append(data)
    if not cells:
        raise SystemExit(f"{run}/cells holds no finished cells: run ssp-gym benchmark first")
    return cells


def main() -> None:
    """Rebuild the report of RUN and write RESULTS.md."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, help="the benchmark's output directory")
    parser.add_argument("--out", type=Path, default=HERE / "RESULTS.md")
    parser.add_argument("--command", default="ssp-gym benchmark --profile results "
                        "--out runs/benchmark-results", help="the command that made RUN")
    parser.add_argument("--wall", default=None, help="wall time of the run, for the header")
    args = parser.parse_args()
    run: Path = args.run
    cfg = BenchmarkConfig.from_dict(json.loads((run / "config.json").read_text()))
    paths_unit = run / "paths" / "unit.json"
    paths_result = json.loads(paths_unit.read_text())["result"] if paths_unit.is_file() else None
    files = write_report(_cells(run), run, cfg, paths_result=paths_result)
    summary = json.loads(files["summary_json"].read_text())
    figures = args.out.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    for png in [run / "collision_success.png", run / "trajectory.png",
                run / "paths" / "path_trajectory.png", run / "paths" / "ablation.png"]:
        if png.is_file():
            shutil.copy(png, figures / png.name)

    ssp = [r for r in summary if r["safety"]]
    collided = [r for r in ssp if r["collision"] > 0]
    lines = [
        "# Benchmark results next to the paper's",
        "",
        f"Produced by `{args.command}` (profile `benchmarks/{cfg.name}.toml`), then "
        f"`python benchmarks/write_results.py {run}`. Machine: {platform.machine()}, "
        "2 CPU cores, no GPU"
        + (f"; wall time {args.wall}" if args.wall else "") + ".",
        "",
        f"Grid: {len(cfg.tasks)} tasks x {len(cfg.zones)} zone shapes x "
        f"{', '.join(cfg.policies)} x bare/SSP, seeds {cfg.seeds} x {cfg.rollouts} rollouts, "
        f"{cfg.demos} demonstrations per task; training budgets "
        + ", ".join(f"{k} {v}" for k, v in cfg.budgets.items() if k in cfg.trained_policies)
        + " (env steps for DEX, gradient steps for DP); safety layer "
        f"`SafetyFilterWrapper({', '.join(f'{k}={v}' for k, v in cfg.filter.items())})` with "
        "the shipped models.",
        "",
        "## The bar",
        "",
        f"* SSP rows with a collision: **{len(collided)} of {len(ssp)}**"
        + ("" if not collided else " (" + ", ".join(
            f"{r['method']} {r['task']} {r['zone']}: {r['collision']:.2f}" for r in collided)
            + ")") + ". Collisions are counted at every physics substep over the 5 checked "
        "tool points.",
    ]
    for zone in cfg.zones:
        for task in cfg.tasks:
            rows = [r for r in ssp if r["zone"] == zone and r["task"] == task]
            if not rows:
                continue
            best = max(rows, key=lambda r: r["success_no_violation"])
            paper = best_ssp_success(zone, task)
            verdict = "clears" if best["success_no_violation"] >= paper - 1e-9 else "misses"
            lines.append(
                f"* {task}, {zone}: our best SSP row {best['method']} succeeds without violation "
                f"in {best['success_no_violation']:.2f} (paper's best SSP row "
                f"{paper:.2f}): {verdict} the bar."
            )
    lines += ["", "![collision and success](figures/collision_success.png)", ""]
    body = (run / "results.md").read_text().split("\n", 1)[1]  # drop the run's own title
    body = body.replace("](collision_success.png)", "](figures/collision_success.png)")
    body = body.replace("](trajectory.png)", "](figures/trajectory.png)")
    body = body.replace("](paths/", "](figures/")
    body = body.replace("![collision and success](figures/collision_success.png)\n", "")
    args.out.write_text("\n".join(lines) + body)
    print(f"wrote {args.out} and {figures}/")


if __name__ == "__main__":
    main()
