"""The scripted bimanual experts over seeded episodes: success, zone hits, instrument clashes.

For each two-arm task and zone setting, runs ``--episodes`` episodes of the scripted expert
(``env.unwrapped.oracle_action``) with reset seeds ``0 .. episodes - 1`` and prints a markdown
table: success rate (``info["is_success"]`` at the time limit), the share of episodes with a
zone hit and with an instrument clash (at any physics substep), the smallest instrument margin
over all episodes, and whether every handover kept the order (``psm1`` lets go only while
``psm2`` holds) and never dropped the object. The expert ignores zones, so with a default zone
every episode is expected to hit it (that is what the safety layer must prevent).

    python benchmarks/bench_bimanual_experts.py --episodes 100
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401  (registers the ids)

TASKS = ("SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0")
ZONES = ("none", "sphere", "cylinder")


def run_episode(env: gym.Env, seed: int) -> dict[str, Any]:
    """One expert episode: success, zone hit, clash, smallest instrument margin, and whether
    the handover kept its order (no step where psm1 let go without psm2 holding, no drop)."""
    obs, info = env.reset(seed=seed)
    held = obs["achieved_goal"][3:5] > 0.5
    ever_held = bool(held.any())
    zone = clash = False
    ordered = True
    margin = info["instrument_margin"]
    while True:
        obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
        now = obs["achieved_goal"][3:5] > 0.5
        if held[0] and not now[0] and not (held[1] and now[1]):
            ordered = False  # psm1 let go while psm2 did not hold
        if ever_held and not now.any() and not info["is_success"]:
            ordered = False  # dropped before the task was done
        ever_held |= bool(now.any())
        held = now
        zone |= info["zone_collision"]
        clash |= info["clash"]
        margin = min(margin, info["instrument_margin"])
        if terminated or truncated:
            break
    return {"success": bool(info["is_success"]), "zone": zone, "clash": clash,
            "margin": margin, "ordered": ordered}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--zones", nargs="+", default=list(ZONES), choices=ZONES)
    args = parser.parse_args()
    print("| task | zone | episodes | success | zone hit | clash | min instrument margin (mm) "
          "| handovers in order | s |")
    print("|---|---|--:|--:|--:|--:|--:|--:|--:|")
    for task in TASKS:
        for zone in args.zones:
            env = gym.make(task, nogo=None if zone == "none" else zone)
            t0 = time.perf_counter()
            rows = [run_episode(env, seed) for seed in range(args.episodes)]
            seconds = time.perf_counter() - t0
            env.close()
            n = len(rows)
            print(f"| {task} | {zone} | {n} | {np.mean([r['success'] for r in rows]):.2f} "
                  f"| {np.mean([r['zone'] for r in rows]):.2f} "
                  f"| {np.mean([r['clash'] for r in rows]):.2f} "
                  f"| {1e3 * min(r['margin'] for r in rows):.2f} "
                  f"| {sum(r['ordered'] for r in rows)} / {n} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
