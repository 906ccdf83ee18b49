"""Safe exploration: collisions *during* training, bare against under the safety filter.

Usage::

    python benchmarks/safe_exploration.py [--tasks NeedleReach NeedlePick] [--zone cylinder]
        [--algos sac dex ppo_lag] [--steps 100000] [--seeds 0] [--episodes 20]
        [--cost-limit 0] [--store-action nominal] [--updates-per-episode 40] [--workers 2]
        [--out runs/safe-exploration]

For every task, seed and algorithm it trains on the env *with* the zone:

- ``sac`` (SAC + HER) and ``dex``: once bare and once under ``SafetyFilterWrapper`` (the
  filter is part of the environment they learn in; their buffers keep the agent's nominal
  action, ``--store-action applied`` the filter's applied one: see
  :class:`ssp_gym.policies.dex.AppliedActionMixin` for why the nominal one is the default here);
  SAC updates as DEX does (``--updates-per-episode`` after each 100-step episode);
- ``ppo_lag``: PPO-Lagrangian, the constrained-RL baseline that learns from ``info["cost"]``
  without a filter (``train_policy("ppo", algo_kwargs={"cost_limit": d})``).

Each run reports its training env's collisions (colliding env steps and episodes with one,
``summary.json`` ``train_collisions``) and, after training, ``--episodes`` held-out episodes
in the condition it was trained in: success, collision rate, success without violation. The
table goes to ``OUT/results.md`` (and ``OUT/results.json``); a finished run (its
``summary.json`` with the same settings) is not trained again, so an interrupted sweep
resumes. The target (issue "safe exploration"): 0 training-time collisions under the filter,
final success within 0.05 of bare training.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

#: (algorithm label, train_policy algo, under the filter) per --algos entry.
SETTINGS: dict[str, list[tuple[str, str, bool]]] = {
    "sac": [("SAC+HER", "sac", False), ("SAC+HER", "sac", True)],
    "dex": [("DEX", "dex", False), ("DEX", "dex", True)],
    "ppo_lag": [("PPO-Lagrangian", "ppo", False)],
}


def finished(job: dict[str, Any]) -> dict[str, Any] | None:
    """The run's ``summary.json`` if it finished with the job's settings, else ``None``."""
    summary_file = Path(job["out"]) / "summary.json"
    if not summary_file.is_file():
        return None
    summary = json.loads(summary_file.read_text())
    want = {k: job[k] for k in ("algo", "env_id", "nogo", "safety", "steps", "seed")}
    if any(summary.get(k) != v for k, v in want.items()) or (
            summary.get("algo_kwargs") or {}) != job["algo_kwargs"]:
        return None
    return summary


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Train (or read back) one run and return its table row."""
    import torch

    torch.set_num_threads(1)
    out = Path(job["out"])
    summary_file = out / "summary.json"
    summary = finished(job)
    if summary is None:
        from ssp_gym.policies import train_policy

        train_policy(job["algo"], job["env_id"], nogo=job["nogo"], safety=job["safety"],
                     steps=job["steps"], demos=100, seed=job["seed"], out=out, eval_every=0,
                     checkpoint_every=0, final_episodes=job["episodes"],
                     demo_root=job["demo_root"], progress=False,
                     algo_kwargs=job["algo_kwargs"] or None)
        summary = json.loads(summary_file.read_text())
    return row(job, summary)


def row(job: dict[str, Any], summary: dict[str, Any]) -> dict[str, Any]:
    """The table row of a finished run."""
    final = summary["final_evaluation"]
    return {"task": job["task"], "method": job["label"],
            "training": (f"under the filter ({job['algo_kwargs']['store_action']} action "
                         "stored)" if job["safety"] else "bare"), "seed": job["seed"],
            "steps": job["steps"], **summary["train_collisions"],
            "train_episodes": job["steps"] // 100, "success": final["success"],
            "collision_rate": final["collision_rate"],
            "success_no_violation": final["success_no_violation"],
            "lagrange_multiplier": summary.get("lagrange_multiplier"),
            "seconds": summary["wall_seconds"]}


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per run."""
    lines = ["| Task | Method | Training | Seed | Env steps | Colliding training steps | "
             "Training episodes with a collision | Final success | Final collision rate | "
             "Final success w/o violation |", "|---|---|---|--:|--:|--:|--:|--:|--:|--:|"]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['method']} | {r['training']} | {r['seed']} | {r['steps']} | "
            f"{r['collision_steps']} | {r['collision_episodes']} of {r['train_episodes']} | "
            f"{r['success']:.2f} | {r['collision_rate']:.2f} | "
            f"{r['success_no_violation']:.2f} |")
    return "\n".join(lines) + "\n"


def verdicts(rows: list[dict[str, Any]]) -> list[str]:
    """One line per (task, method, seed) trained both bare and under the filter: the target
    (0 training-time collisions under the filter, final success within 0.05 of bare)."""
    out = []
    for r in rows:
        if r["training"] == "bare":
            continue
        bare = [b for b in rows if b["training"] == "bare" and b["task"] == r["task"]
                and b["method"] == r["method"] and b["seed"] == r["seed"]]
        if not bare:
            continue
        gap = bare[0]["success"] - r["success"]
        ok = r["collision_steps"] == 0 and gap <= 0.05 + 1e-9
        out.append(f"* {r['task']} {r['method']} seed {r['seed']}: {r['collision_steps']} "
                   f"colliding training steps under the filter, final success "
                   f"{r['success']:.2f} against {bare[0]['success']:.2f} bare: target "
                   f"{'met' if ok else 'not met'}.")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["NeedleReach", "NeedlePick"])
    parser.add_argument("--zone", default="cylinder", choices=["cylinder", "sphere"])
    parser.add_argument("--algos", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--cost-limit", type=float, default=0.0,
                        help="PPO-Lagrangian's cost limit (colliding steps per episode)")
    parser.add_argument("--store-action", choices=["nominal", "applied"], default="nominal",
                        help="under the filter, the action SAC's and DEX's replay buffers keep "
                        "(default nominal: with the applied one SAC settles on pushing into a "
                        "wall, docs/performance.md)")
    parser.add_argument("--updates-per-episode", type=int, default=40,
                        help="SAC's gradient updates after each 100-step episode (40, as DEX "
                        "and the Table II profile; 100: SB3's one per env step)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--report", action="store_true",
                        help="train nothing: write the table of the runs already finished "
                        "(and list the others)")
    parser.add_argument("--out", type=Path, default=Path("runs/safe-exploration"))
    args = parser.parse_args()
    if min(args.steps, args.episodes, args.workers, args.updates_per_episode) < 1:
        raise SystemExit("--steps, --episodes, --updates-per-episode and --workers must be >= 1")
    jobs = []
    for task in args.tasks:
        for seed in args.seeds:
            for name in args.algos:
                for label, algo, safety in SETTINGS[name]:
                    kwargs: dict[str, Any] = (
                        {"cost_limit": args.cost_limit} if name == "ppo_lag" else {})
                    if name == "sac":
                        kwargs.update(train_freq=100, gradient_steps=args.updates_per_episode)
                    mode = "bare"
                    if safety:
                        kwargs["store_action"] = args.store_action
                        mode = f"filtered-{args.store_action}"
                    tag = f"{name}-{task}-{mode}-s{seed}"
                    jobs.append({"task": task, "env_id": f"SSP/{task}-v0", "label": label,
                                 "algo": algo, "safety": safety, "nogo": args.zone,
                                 "steps": args.steps, "seed": seed, "episodes": args.episodes,
                                 "algo_kwargs": kwargs, "out": str(args.out / tag),
                                 "demo_root": str(args.out / "demos")})
    args.out.mkdir(parents=True, exist_ok=True)
    missing: list[str] = []
    if args.report:
        rows = []
        for job in jobs:
            summary = finished(job)
            if summary is None:
                missing.append(Path(job["out"]).name)
            else:
                rows.append(row(job, summary))
    else:
        # the demonstrations once, before the workers read them
        from ssp_gym.policies.demos import demonstrations

        for task in args.tasks:
            demonstrations(f"SSP/{task}-v0", 100, nogo=args.zone, root=args.out / "demos")
        with ProcessPoolExecutor(args.workers) as pool:
            rows = list(pool.map(run_one, jobs))
    (args.out / "results.json").write_text(json.dumps(
        {"rows": rows, "missing": missing}, indent=1))
    text = (f"# Safe exploration: {', '.join(args.tasks)}, default {args.zone}, "
            f"{args.steps} env steps, seeds {args.seeds}\n\n"
            f"`python benchmarks/safe_exploration.py --tasks {' '.join(args.tasks)} --zone "
            f"{args.zone} --algos {' '.join(args.algos)} --steps {args.steps} --seeds "
            f"{' '.join(map(str, args.seeds))} --episodes {args.episodes} --cost-limit "
            f"{args.cost_limit:g} --store-action {args.store_action} --updates-per-episode "
            f"{args.updates_per_episode} --out {args.out}`\n\n" + table(rows)
            + "".join(f"\n{v}" for v in verdicts(rows))
            + (f"\n\nNot trained yet ({len(missing)} of {len(jobs)} runs): "
               f"{', '.join(missing)}.\n" if missing else "\n"))
    (args.out / "results.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
