"""Bare CLF and SSP-CLF success on every task and zone shape, through the benchmark's own cell
code (:func:`ssp_gym.benchmark.rollout.evaluate_cell`, the rows of ``results.md``).

    PYTHONPATH=$PWD nice -n 10 python benchmarks/clf_rows.py --rollouts 10

prints one line per task and zone: success, success without violation and collision rate of
the CLF follower bare and under ``SafetyFilterWrapper(gamma=10)``, over the same seeded episodes
(reset seeds ``10_000 + r``, the benchmark's seed 0).
"""

from __future__ import annotations

import argparse
import json

TASKS = ("NeedleReach", "GauzeRetrieve", "NeedlePick", "PegTransfer")
ZONES = ("cylinder", "sphere")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--zones", nargs="+", default=list(ZONES), choices=ZONES)
    parser.add_argument("--json", help="also write the rates to this file")
    args = parser.parse_args()

    from ssp_gym.benchmark.rollout import evaluate_cell

    table = []
    print(f"{'task':14s} {'zone':9s} | bare: success, no-violation, collision | "
          "SSP: success, no-violation, collision")
    for task in args.tasks:
        for zone in args.zones:
            rates = {}
            for safety in (False, True):
                cell = {"task": f"SSP/{task}-v0", "zone": zone, "algo": "clf", "safety": safety,
                        "seed": args.seed, "rollouts": args.rollouts,
                        "filter": {"gamma": 10.0}}
                rows = evaluate_cell(cell)["rows"]
                n = len(rows)
                rates["ssp" if safety else "bare"] = {
                    k: sum(r[k] for r in rows) / n
                    for k in ("success", "success_no_violation", "collision")}
            b, s = rates["bare"], rates["ssp"]
            print(f"{task:14s} {zone:9s} | {b['success']:.2f} {b['success_no_violation']:.2f} "
                  f"{b['collision']:.2f} | {s['success']:.2f} {s['success_no_violation']:.2f} "
                  f"{s['collision']:.2f}", flush=True)
            table.append({"task": task, "zone": zone, **rates})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rollouts": args.rollouts, "seed": args.seed, "rows": table}, fh, indent=1)


if __name__ == "__main__":
    main()
