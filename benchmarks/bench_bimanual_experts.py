"""The scripted bimanual experts (or the CLF follower) over seeded episodes: success, zone hits,
instrument clashes.

For each two-arm task and zone setting, runs ``--episodes`` episodes of the scripted expert
(``env.unwrapped.oracle_action``; ``--policy clf``: the CLF follower executing the task's
reference plan, ``--saturation`` its CLF step's) with reset seeds ``seed .. seed + episodes - 1``
(``--seed``, default 0) and prints a markdown table: success rate (``info["is_success"]`` at
the time limit), the share of episodes with a zone hit and with an instrument clash (at any
physics substep), the smallest instrument margin over all episodes, and whether every handover
kept the order (``psm1`` lets go only while ``psm2`` holds) and never dropped the object. Both
ignore zones, so with a default zone every episode is expected to hit it (that is what the
safety layer must prevent).

    python benchmarks/bench_bimanual_experts.py --episodes 100
    python benchmarks/bench_bimanual_experts.py --policy clf --zones none --seed 10000
    python benchmarks/bench_bimanual_experts.py --policy clf --saturation clip --zones none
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


def run_episode(env: gym.Env, seed: int, policy: Any = None) -> dict[str, Any]:
    """One episode of ``policy`` (default the expert): success, zone hit, clash, smallest
    instrument margin, and whether the handover kept its order (no step where psm1 let go
    without psm2 holding, no drop)."""
    obs, info = env.reset(seed=seed)
    start = True
    held = obs["achieved_goal"][3:5] > 0.5
    ever_held = bool(held.any())
    zone = clash = False
    ordered = True
    margin = info["instrument_margin"]
    while True:
        if policy is None:
            action = env.unwrapped.oracle_action(obs)
        else:
            action, _ = policy.predict(obs, episode_start=np.array([start]))
        start = False
        obs, _, terminated, truncated, info = env.step(action)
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
    parser.add_argument("--policy", choices=("expert", "clf"), default="expert")
    parser.add_argument("--saturation", default="auto",
                        help="--policy clf: CLFPolicy's saturation (auto, clip, scale, qp)")
    parser.add_argument("--seed", type=int, default=0, help="reset seed of the first episode")
    args = parser.parse_args()
    from ssp_gym.policies import CLFPolicy
    print("| task | zone | episodes | success | zone hit | clash | min instrument margin (mm) "
          "| handovers in order | s |")
    print("|---|---|--:|--:|--:|--:|--:|--:|--:|")
    for task in TASKS:
        for zone in args.zones:
            env = gym.make(task, nogo=None if zone == "none" else zone)
            policy = (CLFPolicy(env, saturation=args.saturation) if args.policy == "clf"
                      else None)
            t0 = time.perf_counter()
            rows = [run_episode(env, seed, policy)
                    for seed in range(args.seed, args.seed + args.episodes)]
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
