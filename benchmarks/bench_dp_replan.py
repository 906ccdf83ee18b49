"""When should a chunked policy re-plan? The shipped diffusion policies, bare and under the safety
filter, with fixed chunk lengths and with the departure rule (``ssp_gym.policies.chunks``).

Each variant sets the executed actions per chunk (``n_action``) and the departure threshold
(``none``: no departure rule) on the loaded shipped policy, then runs the held-out episodes of
``ssp-gym make-pretrained policies`` (reset seeds from 10000): bare without zones, and under
``SafetyFilterWrapper`` with each default zone. It prints, per task and setting, success,
success without violation, collisions, chunks sampled per step and the policy's ms per step,
and writes them as JSON (``--out``).

    python benchmarks/bench_dp_replan.py                       # every variant below, 4 tasks
    python benchmarks/bench_dp_replan.py --variants 8:none 8:0.25:16 --tasks PegTransfer

Variants are ``N_ACTION:THRESHOLD[:HOLD]`` (``HOLD``: steps after a departure with chunks of
2 actions, default 0); the defaults are the shipped behaviour before the departure rule
(``8:none``), ``for_safety_layer`` before it (``2:none``), the departure rule alone at three
thresholds, with short chunks for 8 or 16 steps after a departure, and with
``for_safety_layer`` (``2:0.25:16``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.artifacts.policies import EVAL_EPISODES, EVAL_SEED, SAFETY_ZONES
from ssp_gym.policies import evaluate_policy, load_pretrained, make_env
from ssp_gym.policies.pretrained import PRETRAINED_TASKS, env_id_of

DEFAULT_VARIANTS = ("8:none", "2:none", "8:0.15", "8:0.25", "8:0.5", "8:0.25:8",
                    "8:0.25:16", "2:0.25:16")


def parse_variant(text: str) -> tuple[int, float | None, int]:
    """``"8:0.25:16"`` -> ``(8, 0.25, 16)``; ``"2:none"`` -> ``(2, None, 0)``."""
    n, thr, hold, *_ = (text.split(":") + ["", ""])[:3] + [""]
    return (int(n), None if thr.strip().lower() in ("", "none") else float(thr),
            int(hold) if hold.strip() else 0)


def run(task: str, variant: str, episodes: int, zones: list[str]) -> dict[str, Any]:
    """Every setting of one variant on one task."""
    n_action, threshold, hold = parse_variant(variant)
    policy: Any = load_pretrained("dp", env_id_of(task))
    policy.set_action_horizon(n_action)
    policy.set_departure_threshold(threshold, hold)
    out: dict[str, Any] = {}
    for zone in [None, *zones]:
        env = make_env(env_id_of(task), zone, zone is not None)
        policy.reseed()  # every setting from the same noise, as make-pretrained evaluates
        before = policy.sampling_counts
        t0 = time.perf_counter()
        try:
            res = evaluate_policy(policy, env, episodes, seed=EVAL_SEED).as_dict()
        finally:
            env.close()
        after = policy.sampling_counts
        steps = after["actions"] - before["actions"]
        res["chunks_per_step"] = (after["chunks"] - before["chunks"]) / steps
        res["departures_per_step"] = (after["departures"] - before["departures"]) / steps
        res["wall_s"] = time.perf_counter() - t0
        out["bare" if zone is None else f"ssp-{zone}"] = res
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    ap.add_argument("--tasks", nargs="+", default=list(PRETRAINED_TASKS))
    ap.add_argument("--zones", nargs="+", default=list(SAFETY_ZONES))
    ap.add_argument("--episodes", type=int, default=EVAL_EPISODES)
    ap.add_argument("--out", default="runs/bench_dp_replan.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    results: dict[str, Any] = {}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    print("variant  task           setting        success  w/o viol.  collisions  "
          "chunks/step  departures/step  policy ms/step")
    for variant in args.variants:
        for task in args.tasks:
            res = run(task, variant, args.episodes, args.zones)
            results.setdefault(variant, {})[task] = res
            for setting, r in res.items():
                print(f"{variant:9} {task:14} {setting:14} {r['success']:7.2f}  "
                      f"{r['success_no_violation']:9.2f}  {r['collision_rate']:10.2f}  "
                      f"{r['chunks_per_step']:11.3f}  {r['departures_per_step']:15.3f}  "
                      f"{r['ms_per_step']:14.2f}", flush=True)
            path.write_text(json.dumps(results, indent=1, default=float))
    print("\nmean over tasks (bare success / cylinder w/o violation / sphere w/o violation; "
          "chunks per step bare / cylinder / sphere)")
    for variant, per_task in results.items():
        settings = list(next(iter(per_task.values())))

        def mean(key: str, setting: str, tasks: dict[str, Any] = per_task) -> float:
            return sum(t[setting][key] for t in tasks.values()) / len(tasks)

        succ = " / ".join(f"{mean('success' if s == 'bare' else 'success_no_violation', s):.3f}"
                          for s in settings)
        chunks = " / ".join(f"{mean('chunks_per_step', s):.3f}" for s in settings)
        print(f"{variant:9} {succ}    {chunks}")


if __name__ == "__main__":
    main()
