"""The nominal case under bound adaptation: the scripted expert and the adversary (full speed at
the zone centre) under ``SafetyFilterWrapper`` with ``adapt_bounds`` on and off, on the same
seeded episodes of every task and default zone.

Reports per case: episodes, success without violation, colliding episodes, steps with inflated
bounds, steps reported "violated", and the interventions.

Run: ``python benchmarks/check_adaptation.py [--episodes 20] [--out runs/adaptation.json]``
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.benchmark.scripted import AdversaryPolicy, ExpertPolicy
from ssp_gym.envs.registration import TASKS as TASK_TABLE
from ssp_gym.wrappers import SafetyFilterWrapper

TASKS = [t.env_id for t in TASK_TABLE if t.paper]


def run_case(task: str, shape: str, policy_name: str, adapt: bool, episodes: int) -> dict:
    env = SafetyFilterWrapper(gym.make(task, nogo=shape), adapt_bounds=adapt)
    policy = ExpertPolicy() if policy_name == "expert" else AdversaryPolicy()
    if hasattr(policy, "bind"):
        policy.bind(env)
    out = {"episodes": 0, "success_no_violation": 0, "collided": 0, "inflated_steps": 0,
           "violated_steps": 0, "interventions": 0, "steps": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for ep in range(episodes):
            obs, _ = env.reset(seed=20_000 + ep)
            hit, done, start = False, False, True
            info: dict = {}
            while not done:
                action, _ = policy.predict(obs, episode_start=np.array([start]))
                start = False
                obs, _, term, trunc, info = env.step(action)
                done = term or trunc
                hit |= bool(info["collision"])
                out["inflated_steps"] += int(info["safety"]["bounds_inflated"])
                out["violated_steps"] += int(info["safety"]["status"] == "violated")
                out["interventions"] += int(info["safety"]["intervened"])
                out["steps"] += 1
            out["episodes"] += 1
            out["collided"] += int(hit)
            out["success_no_violation"] += int(bool(info["is_success"]) and not hit)
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--out", default="runs/adaptation.json")
    args = ap.parse_args()
    cases = [(t, z, p, a) for t in TASKS for z in ("cylinder", "sphere")
             for p in ("expert", "adversary") for a in (True, False)]
    rows = []
    for task, shape, pol, adapt in tqdm(cases, desc="cases"):
        rows.append({"task": task, "zone": shape, "policy": pol, "adapt_bounds": adapt,
                     **run_case(task, shape, pol, adapt, args.episodes)})
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=1))
    print(f"{'task':22s} {'zone':8s} {'policy':9s} adapt  ok/eps  collided  inflated  violated")
    for r in rows:
        print(f"{r['task']:22s} {r['zone']:8s} {r['policy']:9s} {str(r['adapt_bounds']):5s} "
              f"{r['success_no_violation']:3d}/{r['episodes']:<3d} {r['collided']:8d} "
              f"{r['inflated_steps'] / r['steps']:9.3f} {r['violated_steps']:9d}")


if __name__ == "__main__":
    main()
