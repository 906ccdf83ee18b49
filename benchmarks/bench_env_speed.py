"""Environment speed: control steps per second per task, scripted expert, no rendering.

Usage::

    python benchmarks/bench_env_speed.py [--steps 2000] [--nogo none|sphere|cylinder]

Runs in one process on one core (PyBullet DIRECT is single-threaded). Episodes are reset as
they end; the reset time is included. Targets (issue 2): at least 500 steps/s for NeedleReach and
PathFollow, at least 200 for PegTransfer.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.envs.registration import ENV_IDS

TARGETS = {"SSP/NeedleReach-v0": 500.0, "SSP/PathFollow-v0": 500.0, "SSP/PegTransfer-v0": 200.0}


def steps_per_second(env_id: str, steps: int, nogo: str | None, **kwargs: object) -> float:
    """Expert steps per second over ``steps`` control steps (resets included)."""
    env = gym.make(env_id, nogo=nogo, **kwargs)
    try:
        obs, _ = env.reset(seed=0)
        episode = 0
        start = time.perf_counter()
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(env.unwrapped.oracle_action(obs))
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=episode)
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="control steps per task")
    parser.add_argument("--nogo", default="none", choices=["none", "sphere", "cylinder"])
    args = parser.parse_args()
    nogo = None if args.nogo == "none" else args.nogo
    print(f"{'task':34s} {'steps/s':>9s} {'target':>7s}  (nogo={nogo}, {args.steps} steps)")
    cases: list[tuple[str, str, dict[str, object]]] = []
    for env_id in ENV_IDS:
        if env_id == "SSP/PathFollow-v0":
            for path in ("straight", "circular", "triangular"):
                cases.append((env_id, f"{env_id} ({path})", {"path": path}))
        else:
            cases.append((env_id, env_id, {}))
    for env_id, label, kwargs in cases:
        rate = steps_per_second(env_id, args.steps, nogo, **kwargs)
        target = TARGETS.get(env_id)
        mark = "" if target is None else (" ok" if rate >= target else " BELOW")
        tgt = "-" if target is None else f"{target:.0f}"
        print(f"{label:34s} {rate:9.0f} {tgt:>7s}{mark}")


if __name__ == "__main__":
    main()
