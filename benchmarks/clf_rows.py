"""Bare CLF and SSP-CLF success on every task and zone shape, through the benchmark's own cell
code (:func:`ssp_gym.benchmark.grid.rollout.evaluate_cell`, the rows of ``results.md``).

    PYTHONPATH=$PWD nice -n 10 python benchmarks/clf_rows.py --rollouts 10

prints one line per task and zone: success, success without violation and collision rate of
the CLF follower bare and under ``SafetyFilterWrapper(gamma=10)``, over the same seeded episodes
(reset seeds ``10_000 + r``, the benchmark's seed 0), and the mean step of the first success
(a direct loop over the same episodes: how fast, not only whether, the task is done).
"""

from __future__ import annotations

import argparse
import json
import math

TASKS = ("NeedleReach", "GauzeRetrieve", "NeedlePick", "PegTransfer")
ZONES = ("cylinder", "sphere")


def first_success_step(task: str, zone: str, safety: bool, seed: int, rollouts: int) -> float:
    """Mean step (1-based) of the first success over the cell's episodes (NaN if none)."""
    import gymnasium as gym
    import numpy as np

    from ssp_gym.benchmark.grid.rollout import reset_seed
    from ssp_gym.policies import CLFPolicy
    from ssp_gym.wrappers import SafetyFilterWrapper

    env = gym.make(f"SSP/{task}-v0", nogo=zone)
    if safety:
        env = SafetyFilterWrapper(env, gamma=10.0)
    policy = CLFPolicy(env)
    steps = []
    for r in range(rollouts):
        obs, _ = env.reset(seed=reset_seed(seed, r))
        done, t = False, 0
        while not done:
            action, _ = policy.predict(obs, episode_start=np.array([t == 0]))
            obs, _, terminated, truncated, info = env.step(action)
            t += 1
            if info["is_success"]:
                steps.append(t)
                break
            done = terminated or truncated
    env.close()
    return float(np.mean(steps)) if steps else math.nan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--zones", nargs="+", default=list(ZONES), choices=ZONES)
    parser.add_argument("--json", help="also write the rates to this file")
    args = parser.parse_args()

    from ssp_gym.benchmark.grid.rollout import evaluate_cell

    table = []
    print(f"{'task':14s} {'zone':9s} | bare: success, no-violation, collision, first success "
          "| SSP: success, no-violation, collision, first success")
    for task in args.tasks:
        for zone in args.zones:
            rates = {}
            for safety in (False, True):
                cell = {"task": f"SSP/{task}-v0", "zone": zone, "algo": "clf", "safety": safety,
                        "seed": args.seed, "rollouts": args.rollouts,
                        "filter": {"gamma": 10.0}}
                rows = evaluate_cell(cell)["rows"]
                n = len(rows)
                rate = {k: sum(r[k] for r in rows) / n
                        for k in ("success", "success_no_violation", "collision")}
                rate["first_success_step"] = first_success_step(task, zone, safety, args.seed,
                                                                args.rollouts)
                rates["ssp" if safety else "bare"] = rate
            b, s = rates["bare"], rates["ssp"]
            print(f"{task:14s} {zone:9s} | {b['success']:.2f} {b['success_no_violation']:.2f} "
                  f"{b['collision']:.2f} {b['first_success_step']:.1f} | {s['success']:.2f} "
                  f"{s['success_no_violation']:.2f} {s['collision']:.2f} "
                  f"{s['first_success_step']:.1f}", flush=True)
            table.append({"task": task, "zone": zone, **rates})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rollouts": args.rollouts, "seed": args.seed, "rows": table}, fh, indent=1)


if __name__ == "__main__":
    main()
