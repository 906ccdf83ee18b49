"""Benchmark of the policies against the issue's targets (no zones, 20 evaluation rollouts).

Targets:

* DEX: success >= 0.9 on ``SSP/NeedleReach-v0`` and ``SSP/NeedlePick-v0`` within 100k env steps
  (the paper: 1.00 and 0.94);
* behaviour cloning (BC) and the CLF follower: >= 0.9 on ``SSP/NeedleReach-v0``;
* the diffusion policy (DP): >= 0.9 on each of ``SSP/NeedleReach-v0``, ``SSP/NeedlePick-v0``,
  ``SSP/GauzeRetrieve-v0`` and ``SSP/PegTransfer-v0`` within the paper's 20k gradient steps.

Every run goes through :func:`ssp_gym.policies.train_policy` (the same code as ``ssp-gym train``)
and writes its output directory under ``--out``; the script prints one row per run (success,
success without violation, training wall time, wall time per 10k training steps: env steps for
DEX, gradient steps for BC/DP; evaluations excluded) and writes ``results.json``.

Run everything (DEX for 100k steps takes long on a CPU; see ``--steps``)::

    nice -n 10 python benchmarks/train_policies.py --out runs/bench

or a subset, e.g. ``--runs bc:SSP/NeedleReach-v0 dp:SSP/NeedleReach-v0 --steps dex=20000``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ssp_gym.policies import train_policy
from ssp_gym.policies.training import DEFAULT_STEPS

#: (algorithm, env id, target success) of the issue.
TARGETS: list[tuple[str, str, float]] = [
    ("clf", "SSP/NeedleReach-v0", 0.9),
    ("bc", "SSP/NeedleReach-v0", 0.9),
    ("dp", "SSP/NeedleReach-v0", 0.9),
    ("dp", "SSP/NeedlePick-v0", 0.9),
    ("dp", "SSP/GauzeRetrieve-v0", 0.9),
    ("dp", "SSP/PegTransfer-v0", 0.9),
    ("dex", "SSP/NeedleReach-v0", 0.9),
    ("dex", "SSP/NeedlePick-v0", 0.9),
]


def _parse_steps(items: list[str]) -> dict[str, int]:
    out = dict(DEFAULT_STEPS)
    for item in items:
        algo, _, value = item.partition("=")
        if algo not in DEFAULT_STEPS or not value.isdigit() or int(value) < 1:
            raise SystemExit(f"--steps takes ALGO=N with ALGO in {sorted(DEFAULT_STEPS)}, "
                             f"got {item!r}")
        out[algo] = int(value)
    return out


def main() -> None:
    """Run the selected targets and print/write the results."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="*", default=None,
                        help="ALGO:ENV pairs to run (default: every target)")
    parser.add_argument("--steps", nargs="*", default=[], help="ALGO=N budget overrides")
    parser.add_argument("--demos", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=20, help="final evaluation rollouts")
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--demo-root", default=None, help="Minari root (default Minari's)")
    args = parser.parse_args()
    steps = _parse_steps(args.steps)
    targets = TARGETS
    if args.runs:
        wanted = {tuple(r.split(":", 1)) for r in args.runs}
        targets = [t for t in TARGETS if (t[0], t[1]) in wanted]
        unknown = wanted - {(t[0], t[1]) for t in TARGETS}
        if unknown:
            raise SystemExit(f"not a target: {sorted(unknown)}; targets: "
                             f"{[f'{a}:{e}' for a, e, _ in TARGETS]}")
    out = Path(args.out)
    results = []
    print(f"{'algo':5} {'env':22} {'steps':>7} {'success':>8} {'no-viol':>8} {'target':>6} "
          f"{'wall s':>8} {'s/10k':>7}")
    for algo, env_id, target in targets:
        t0 = time.perf_counter()
        res = train_policy(
            algo, env_id, steps=steps[algo], demos=args.demos, seed=args.seed,
            out=out / f"{algo}-{env_id.split('/')[-1]}", eval_every=args.eval_every,
            eval_episodes=10, checkpoint_every=0, final_episodes=args.episodes,
            demo_root=args.demo_root, progress=False, threads=1,
        )
        row = {
            "algo": algo, "env_id": env_id, "steps": steps[algo], "target": target,
            "success": res.final["success"],
            "success_no_violation": res.final["success_no_violation"],
            "wall_seconds": res.wall_seconds,
            "seconds_per_10k_steps": res.seconds_per_10k_steps,
            "total_seconds": time.perf_counter() - t0,
            "evaluations": [{"step": e["step"], "success": e["success"]}
                            for e in res.evaluations],
            "met": res.final["success"] >= target,
        }
        results.append(row)
        print(f"{algo:5} {env_id:22} {steps[algo]:7d} {row['success']:8.2f} "
              f"{row['success_no_violation']:8.2f} {target:6.2f} {res.wall_seconds:8.1f} "
              f"{res.seconds_per_10k_steps:7.1f}", flush=True)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
