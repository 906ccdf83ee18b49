"""The behavioural tube in the world frame and in the task frame, at 100 and 1000 demonstrations.

Runs the grid of the ``tube_frames`` profile (SSP-CLF and the shipped SSP-DP and SSP-DEX
under the joint QP, every task and default zone shape) once per ``[task_space]`` variant, frame
``"absolute"`` or ``"task"`` times 100 or 1000 scripted demonstrations, all into one output
directory (:mod:`ssp_gym.benchmark.grid.tube_frames`), then writes ``tube_frames.json`` there: per
variant and policy the success, success without violation, collision rate and fraction of
relaxed steps over all cells, and every cell's numbers.

    python benchmarks/tube_frames.py --out benchmarks/tube_frames_run
    python benchmarks/write_results.py RUN --tube-frames benchmarks/tube_frames_run

An interrupted run resumes (finished cells are kept).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ssp_gym.benchmark.grid.config import load_config
from ssp_gym.benchmark.grid.runner import run_benchmark
from ssp_gym.benchmark.grid.tube_frames import DEMOS, FRAMES, frame_variant, frames_summary

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=HERE / "tube_frames_run")
    parser.add_argument("--config", default="tube_frames",
                        help="a profile name or TOML path (default the shipped tube_frames)")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    base = load_config(args.config)
    t0 = time.perf_counter()
    for frame in FRAMES:
        for demos in DEMOS:
            print(f"frame={frame} demos={demos}", flush=True)
            run_benchmark(frame_variant(base, frame, demos), args.out, workers=args.workers,
                          report=False, progress=False)
    result = frames_summary(base, args.out)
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
