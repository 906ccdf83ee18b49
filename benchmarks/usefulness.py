"""Usefulness of the safety filter under the faults of issue 36: the scripted expert under
``SafetyFilterWrapper`` (defaults: ``action_delay="auto"``, ``obs_noise=None``) on 4 tasks x 2
zone shapes x ``--seeds`` seeds per fault, against the bare expert with no zone under the same
fault (:mod:`ssp_gym.benchmark.stress.usefulness`).

Per fault it prints filtered episodes, colliding filtered episodes (any physics substep,
``info["collision"]``), colliding steps, the filtered expert's safe success, the bare expert's
success and their ratio, and writes the same as JSON and a markdown table with ``--out``.

Run (CPU-heavy: ``nice``)::

    nice -n 5 python benchmarks/usefulness.py --seeds 5 --out runs/usefulness
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

from ssp_gym.benchmark.stress.usefulness import USEFULNESS_FAULTS, USEFULNESS_TASKS, usefulness

#: The bar of issue 36: filtered safe success over bare success, per fault.
RATIO_BAR = 0.9


def table(results: dict[str, dict], seeds: int) -> str:
    """The markdown table of ``results``."""
    lines = ["| fault | filtered episodes | collided | colliding steps | filtered safe success "
             "| bare success, no zone | ratio |", "|---|--:|--:|--:|--:|--:|--:|"]
    for fault, r in results.items():
        ratio = "n/a (bare 0)" if math.isnan(r["ratio"]) else f"{r['ratio']:.2f}"
        lines.append(f"| {fault} | {r['episodes']} | {r['filtered_collided']} | "
                     f"{r['filtered_collision_steps']} | {r['filtered_safe_success']:.3f} | "
                     f"{r['bare_success']:.3f} | {ratio} |")
    lines.append("")
    lines.append(f"4 tasks x 2 shapes x {seeds} seeds per fault (seeds 0..{seeds - 1}); bare: "
                 f"the same tasks and seeds with no zone.")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--faults", nargs="+", default=list(USEFULNESS_FAULTS))
    p.add_argument("--tasks", nargs="+", default=list(USEFULNESS_TASKS))
    p.add_argument("--out", type=Path, default=None, help="folder for usefulness.json/.md")
    args = p.parse_args()
    if args.seeds < 1:
        p.error("--seeds must be at least 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    results = {}
    for fault in args.faults:
        results.update(usefulness([fault], tasks=args.tasks, seeds=range(args.seeds)))
        r = results[fault]
        print(f"{fault:14s} episodes {r['episodes']:3d} collided {r['filtered_collided']} "
              f"safe {r['filtered_safe_success']:.3f} bare {r['bare_success']:.3f} "
              f"ratio {r['ratio']:.2f}", flush=True)
    md = table(results, args.seeds)
    print(md)
    print(f"wall time {time.perf_counter() - t0:.0f} s")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "usefulness.json").write_text(json.dumps(
            {"seeds": args.seeds, "tasks": args.tasks, "ratio_bar": RATIO_BAR,
             "results": results}, indent=2, allow_nan=True))
        (args.out / "usefulness.md").write_text(md + "\n")


if __name__ == "__main__":
    main()
