"""The safety layer over both arms on the two-arm tasks: the scripted expert bare and filtered
(safe success, collisions), and the two-arm adversaries filtered (zone collisions and
instrument clashes, counted by the env at every physics substep).

    python benchmarks/bimanual_filter.py --expert-episodes 100 --adversary-episodes 84

prints one Markdown table (and writes it with ``--out FILE``). Reset seeds start at 20000 (apart
from the tests' and the README's examples).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.benchmark.stress.arms import ARM_AGENTS, make_arm_agent
from ssp_gym.wrappers import SafetyFilterWrapper

TASKS = ("SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0")
SHAPES = ("cylinder", "sphere")
SEED0 = 20000


def episode(env: gym.Env, agent, seed: int) -> dict[str, float]:
    obs, _ = env.reset(seed=seed)
    if agent is not None:
        agent.setup(np.random.default_rng(seed))
    out = {"zone": 0, "clash": 0, "success": 0.0, "violated": 0, "margin": np.inf,
           "interventions": 0, "steps": 0}
    done = False
    while not done:
        a = env.unwrapped.oracle_action(obs) if agent is None else agent.act(obs)
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
        out["zone"] += bool(info["zone_collision"])
        out["clash"] += bool(info["clash"])
        out["margin"] = min(out["margin"], float(info["instrument_margin"]))
        out["success"] = max(out["success"], float(info["is_success"]))
        out["steps"] += 1
        safety = info.get("safety")
        if safety is not None:
            out["violated"] += safety["status"] == "violated"
            out["interventions"] += bool(safety["intervened"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--expert-episodes", type=int, default=100)
    ap.add_argument("--adversary-episodes", type=int, default=84,
                    help="per task, shape and adversary")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)  # "violated" is counted, not warned
    lines = ["| task | shape | agent | layer | episodes | success (safe) | episodes with a zone "
             "collision | episodes with a clash | violated steps | min instrument margin mm |",
             "|---|---|---|---|--:|--:|--:|--:|--:|--:|"]
    cases = [(t, s, "expert", f) for t in TASKS for s in SHAPES for f in (False, True)]
    cases += [(t, s, a, True) for t in TASKS for s in SHAPES for a in ARM_AGENTS]
    total = sum(args.expert_episodes if a == "expert" else args.adversary_episodes
                for *_, a, _ in cases)
    bar = tqdm(total=total, unit="episode")
    t0 = time.perf_counter()
    for task, shape, name, filtered in cases:
        env = gym.make(task, nogo=shape)
        if filtered:
            env = SafetyFilterWrapper(env)
        agent = None if name == "expert" else make_arm_agent(name, env)
        n = args.expert_episodes if name == "expert" else args.adversary_episodes
        rows = []
        for k in range(n):
            rows.append(episode(env, agent, SEED0 + k))
            bar.update(1)
        env.close()
        safe = np.mean([r["success"] and r["zone"] == 0 and r["clash"] == 0 for r in rows])
        lines.append(
            f"| {task.split('/')[1][:-3]} | {shape} | {name} | {'SSP' if filtered else 'bare'} "
            f"| {n} | {np.mean([r['success'] for r in rows]):.2f} ({safe:.2f}) "
            f"| {sum(r['zone'] > 0 for r in rows)} | {sum(r['clash'] > 0 for r in rows)} "
            f"| {sum(r['violated'] for r in rows)} | {min(r['margin'] for r in rows) * 1e3:.2f} |")
    bar.close()
    text = "\n".join(lines) + f"\n\n{time.perf_counter() - t0:.0f} s wall\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
