"""How well the single-arm model's calibrated bounds cover the two arms under the filter: per
state dimension, the share of filtered transitions whose derivative residual
``|(s' - s) / dt - f(s) - g(s) a|`` lies within ``e_sdot`` (the composed model of
:func:`ssp_gym.wrappers.multi_arm.multi_arm_plant`, ``a`` the applied action).

    python benchmarks/bimanual_coverage.py --episodes 40

Agents: the scripted expert and uniform random actions, each under ``SafetyFilterWrapper`` with
the default cylinder and sphere; reset seeds from 40000.
"""

from __future__ import annotations

import argparse
import warnings

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401
from ssp_gym.wrappers import SafetyFilterWrapper

TASKS = ("SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=40, help="per task, zone and agent")
    args = ap.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    print("| task | agent | transitions | coverage per dimension (psm1 x y z, psm2 x y z) | "
          "largest residual / e_sdot |")
    print("|---|---|--:|---|---|")
    for task in TASKS:
        for agent in ("expert", "random"):
            res = []
            for shape in ("cylinder", "sphere"):
                env = SafetyFilterWrapper(gym.make(task, nogo=shape))
                rng = np.random.default_rng(0)
                for k in range(args.episodes):
                    obs, _ = env.reset(seed=40000 + k)
                    plant = env.plant
                    s = plant.state(obs)
                    done = False
                    while not done:
                        a = (env.unwrapped.oracle_action(obs) if agent == "expert"
                             else rng.uniform(-1, 1, 10).astype(np.float32))
                        obs, _, term, trunc, info = env.step(a)
                        done = term or trunc
                        s2 = plant.state(obs)
                        f, g = plant.model.fg(s)
                        u = np.asarray(info["safety"]["action"], float)[plant.action_indices]
                        res.append(((s2 - s) / plant.dt - f - g @ u) / plant.e_sdot)
                        s = s2
                env.close()
            r = np.abs(np.array(res))
            cov = " / ".join(f"{c:.4f}" for c in (r <= 1.0).mean(axis=0))
            worst = " / ".join(f"{w:.2f}" for w in r.max(axis=0))
            print(f"| {task.split('/')[1][:-3]} | {agent} | {len(r)} | {cov} | {worst} |")


if __name__ == "__main__":
    main()
