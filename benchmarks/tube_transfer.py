"""Does the behavioural tube let the scripted expert finish on goals no demonstration had?

``TaskSpaceWrapper`` stacked with ``SafetyFilterWrapper`` in both orders, every argument at its
default (the task frame, the paper's 100 scripted demonstrations, radius 2 scaled units, the
shipped models), the scripted expert ``env.unwrapped.oracle_action(obs)`` as the nominal policy, on
fresh reset seeds (``--first-seed`` on; the default demonstrations use seeds 0 to 99), for every
task and default zone shape. Per task, shape and order: safe successes (success at the last
step and no collision at any physics substep) and collisions.

    python benchmarks/tube_transfer.py                       # the defaults, 20 seeds per cell
    python benchmarks/tube_transfer.py --frame absolute      # the world-frame tube instead
    python benchmarks/tube_transfer.py --seeds 3 --json out.json

``--frame`` and ``--demos`` change only those two arguments of ``TaskSpaceWrapper`` (``--demos``
N uses the first N scripted demonstrations, reset seeds ``0 .. N - 1``, collected into
Minari's store once).

    python benchmarks/tube_transfer.py --timing      # the task frame's cost per step

``--timing`` instead steps the joint stack with the tube in the task frame and in the world
frame alternately (NeedlePick, sphere, the expert, ``--seeds`` episodes of 100 steps each) and
prints min / median milliseconds per step of each, and the microseconds per call of reading the
frame from an observation (``TaskSpaceWrapper.observe``).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper

TASKS = ("NeedleReach", "GauzeRetrieve", "NeedlePick", "PegTransfer")
SHAPES = ("cylinder", "sphere")
ORDERS = ("filter(tube(env))", "tube(filter(env))")
#: First reset seed of the measured episodes (clear of the demonstrations' 0 .. 999).
FIRST_SEED = 20_000


def make_stack(task: str, shape: str, order: str, tube: dict[str, Any]) -> gym.Env:
    """The joint stack of ``order`` on ``task`` with zone ``shape``."""
    base = gym.make(f"SSP/{task}-v0", nogo=shape)
    if order == ORDERS[0]:
        return SafetyFilterWrapper(TaskSpaceWrapper(base, **tube))
    return TaskSpaceWrapper(SafetyFilterWrapper(base), **tube)


def run_cell(env: gym.Env, seeds: range) -> dict[str, Any]:
    """Roll the expert out on ``seeds``: safe successes, collisions, relaxed steps."""
    safe = collided = relaxed = steps = 0
    failed = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        hit = False
        info: dict[str, Any] = {}
        for _ in range(100):
            obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
            hit |= bool(info["collision"])
            relaxed += info["safety"]["status"] == "relaxed"
            steps += 1
            if terminated or truncated:
                break
        ok = bool(info["is_success"]) and not hit
        safe += ok
        collided += hit
        if not ok:
            failed.append(seed)
    return {"episodes": len(seeds), "safe_success": safe, "collisions": collided,
            "relaxed_steps": relaxed / max(steps, 1), "failed_seeds": failed}


def timing(episodes: int, first_seed: int) -> None:
    """The task frame's cost per step, side by side with the world frame (module docstring)."""
    import timeit

    stacks = {frame: make_stack("NeedlePick", "sphere", ORDERS[0], {"frame": frame})
              for frame in ("task", "absolute")}
    per_step: dict[str, list[float]] = {frame: [] for frame in stacks}
    for k in range(episodes):
        for frame, env in stacks.items():
            obs, _ = env.reset(seed=first_seed + k)
            t0 = time.perf_counter()
            for _ in range(100):
                obs, *_ = env.step(env.unwrapped.oracle_action(obs))
            per_step[frame].append((time.perf_counter() - t0) * 10.0)  # ms per step
    for frame, ms in per_step.items():
        print(f"{frame:8s} ms per step: min {min(ms):.3f}  median {np.median(ms):.3f}")
    layer = stacks["task"].env
    n = 20_000
    best = min(timeit.repeat(lambda: layer.observe(obs), number=n, repeat=5)) / n
    print(f"observe: {best * 1e6:.1f} us per call")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=20, help="episodes per cell")
    parser.add_argument("--first-seed", type=int, default=FIRST_SEED)
    parser.add_argument("--frame", default=None, help="TaskSpaceWrapper frame (default: its own)")
    parser.add_argument("--demos", type=int, default=None,
                        help="scripted demonstrations (default: the wrapper's)")
    parser.add_argument("--radius", type=float, default=None)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES))
    parser.add_argument("--json", default=None, help="also write the cells here")
    parser.add_argument("--timing", action="store_true",
                        help="time the task frame against the world frame instead")
    args = parser.parse_args()
    if args.timing:
        timing(args.seeds, args.first_seed)
        return
    tube: dict[str, Any] = {}
    if args.frame is not None:
        tube["frame"] = args.frame
    if args.radius is not None:
        tube["radius"] = args.radius
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    cells = []
    t0 = time.perf_counter()
    print("| Task | Zone | Stack | Safe success | Collisions | Relaxed steps | Failed seeds |")
    print("|---|---|---|--:|--:|--:|---|")
    for task in args.tasks:
        if args.demos is not None:
            from ssp_gym.benchmark.grid.rollout import barrier_demonstrations

            tube["demonstrations"] = list(barrier_demonstrations(f"SSP/{task}-v0", args.demos))
        for shape in args.shapes:
            for order in ORDERS:
                env = make_stack(task, shape, order, tube)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # the per-episode 'violated' warning
                    cell = run_cell(env, seeds)
                env.close()
                cell.update(task=task, zone=shape, order=order)
                cells.append(cell)
                print(f"| {task} | {shape} | `{order}` | {cell['safe_success']}/{len(seeds)} | "
                      f"{cell['collisions']} | {cell['relaxed_steps']:.2f} | "
                      f"{cell['failed_seeds'] or '-'} |", flush=True)
    rate = [c["safe_success"] / c["episodes"] for c in cells]
    print(f"\nlowest safe success {min(rate):.2f}, mean {np.mean(rate):.2f}; collisions "
          f"{sum(c['collisions'] for c in cells)} in {sum(c['episodes'] for c in cells)} "
          f"episodes; {time.perf_counter() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"settings": {**{k: v for k, v in tube.items() if k != "demonstrations"},
                                    "demos": args.demos, "seeds": list(seeds)},
                       "cells": cells}, fh, indent=1)


if __name__ == "__main__":
    main()
