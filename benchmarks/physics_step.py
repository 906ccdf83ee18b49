"""How coarse a physics step the PSM scene takes: where the limits of
``ssp_gym.envs.settings.MAX_PHYSICS_DT`` and ``MAX_PHYSICS_SUBSTEPS`` come from.

For each physics step ``dt`` (``control_dt = 10 * dt``, 10 substeps) the script resets
NeedlePick, GauzeRetrieve and PegTransfer on a few seeds, holds the tool still (zero action) for
60 control steps and reports the lowest height of the object's centre above the tray's top
surface (``z = 0``; the PegTransfer block rests on the peg board): a resting needle (1.6 mm
thick) and gauze square (1 mm) sink into the tray the more the coarser the step, and fall
through it past some step. It also counts the scripted expert's successes at each step (the
same seeds, 100 steps), and times one control step at ``MAX_PHYSICS_SUBSTEPS`` substeps (the
work bound). Prints a Markdown table.

    python benchmarks/physics_step.py            # the table of benchmarks/PHYSICS_STEP.md
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401
from ssp_gym.envs import settings

TASKS = ("SSP/NeedlePick-v0", "SSP/GauzeRetrieve-v0", "SSP/PegTransfer-v0")
STEPS = (0.005, 0.01, 0.015, 0.02, 0.0225, 0.0235, 0.024, 0.025, 0.03)
#: Observation entry of the object's height (NeedlePick, GauzeRetrieve, PegTransfer).
OBJECT_Z = 9


def lowest_object_height(task: str, dt: float, seeds: int, steps: int) -> float:
    """The object's lowest centre height (m) over ``seeds`` still episodes at physics step
    ``dt``; the object rests on the tray (or on the peg board) at the start."""
    env = gym.make(task, control_dt=10 * dt, physics_substeps=10) if dt <= \
        settings.MAX_PHYSICS_DT else _unchecked(task, dt)
    low = np.inf
    for seed in range(seeds):
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            obs, *_ = env.step(np.zeros(5))
            low = min(low, float(obs["observation"][OBJECT_Z]))
    env.close()
    return low


def expert_successes(task: str, dt: float, seeds: int) -> int:
    """Successful scripted-expert episodes out of ``seeds`` at physics step ``dt``."""
    env = gym.make(task, control_dt=10 * dt, physics_substeps=10) if dt <= \
        settings.MAX_PHYSICS_DT else _unchecked(task, dt)
    wins = 0
    for seed in range(seeds):
        obs, _ = env.reset(seed=seed)
        info: dict = {}
        for _ in range(100):
            obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
        wins += bool(info["is_success"])
    env.close()
    return wins


def _unchecked(task: str, dt: float) -> gym.Env:
    """The env with a physics step beyond the limit (the check lifted for this measurement)."""
    saved = settings.MAX_PHYSICS_DT
    settings.MAX_PHYSICS_DT = dt
    try:
        return gym.make(task, control_dt=10 * dt, physics_substeps=10)
    finally:
        settings.MAX_PHYSICS_DT = saved


def step_seconds(substeps: int, repeats: int = 20) -> float:
    """Median wall time of one NeedlePick control step (default cylinder) at ``substeps``."""
    env = gym.make("SSP/NeedlePick-v0", nogo="cylinder", physics_substeps=substeps,
                   control_dt=substeps * 0.01)
    obs, _ = env.reset(seed=0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        obs, *_ = env.step(env.unwrapped.oracle_action(obs))
        times.append(time.perf_counter() - t0)
    env.close()
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    print("| physics step (s) | " + " | ".join(f"{t.split('/')[1]}: lowest object centre, "
                                           "expert successes" for t in TASKS) + " |")
    print("|---|" + "---|" * len(TASKS))
    for dt in STEPS:
        cells = []
        for task in TASKS:
            z = lowest_object_height(task, dt, args.seeds, args.steps)
            wins = expert_successes(task, dt, args.seeds)
            cells.append((f"{1e3 * z:+.2f} mm" if abs(z) < 1.0 else f"{z:+.3g} m (fell)")
                         + f", expert {wins}/{args.seeds}")
        print(f"| {dt:g} | " + " | ".join(cells) + " |")
    n = settings.MAX_PHYSICS_SUBSTEPS
    print(f"\none control step at {n} substeps (NeedlePick, cylinder): "
          f"{1e3 * step_seconds(n):.1f} ms median")


if __name__ == "__main__":
    main()
