"""Cost of the diffusion policy on one CPU thread: sampling per env step (amortised over the
action horizon) and one training step, against the issue's targets (2 ms per step, 20k training
steps in 5 min, i.e. 15 ms per step).

Sampling: a trained policy file rolls out ``--episodes`` episodes of its task; every ``predict``
is timed and each episode gives the mean cost per step (a sample every ``n_action`` steps, a
queue pop in between). Training: ``--train-steps`` gradient steps of
:func:`ssp_gym.policies.train_diffusion` with the default settings on the task's
demonstrations, timed as a whole. On shared cores the minimum over episodes and repeats is the
least disturbed number, and the thread's CPU time (``time.thread_time``) leaves out the time
other processes held the core; every figure is an upper bound of the idle cost::

    taskset -c 0 python benchmarks/bench_diffusion.py --policy runs/dp/policy.pt \\
        --env SSP/PegTransfer-v0 --demo-root runs/dp/minari
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium as gym
import numpy as np
import torch

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.policies import DiffusionConfig, demonstrations, load_policy, train_diffusion
from ssp_gym.policies.diffusion_training import training_windows


def sampling_ms(policy_path: str, env_id: str, episodes: int, gripper: str = "file"
                ) -> tuple[list[float], list[float]]:
    """Mean ``predict`` milliseconds per env step of each episode: wall and CPU time.
    ``gripper``: ``"file"`` keeps the file's ``gripper_entry``, ``"none"`` or an index sets it."""
    policy = load_policy(policy_path, "dp")
    if gripper != "file":
        policy.set_gripper_entry(None if gripper == "none" else int(gripper))
    env = gym.make(env_id)
    wall, cpu = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=10_000 + ep)
        spent, spent_cpu, steps, done = 0.0, 0.0, 0, False
        while not done:
            t0, c0 = time.perf_counter(), time.thread_time()
            action, _ = policy.predict(obs, episode_start=np.array([steps == 0]))
            spent += time.perf_counter() - t0
            spent_cpu += time.thread_time() - c0
            steps += 1
            obs, _, terminated, truncated, _ = env.step(action)
            done = bool(terminated or truncated)
        wall.append(1e3 * spent / steps)
        cpu.append(1e3 * spent_cpu / steps)
    env.close()
    return wall, cpu


def training_ms(env_id: str, demo_root: str | None, steps: int, repeats: int
                ) -> tuple[list[float], list[float]]:
    """Milliseconds per gradient step of ``repeats`` short default trainings: wall and CPU."""
    demos = demonstrations(env_id, 100, root=demo_root)
    cfg = DiffusionConfig()
    n = training_windows(demos, cfg)[1].shape[0]  # the samples it trains on (idle tails cut)
    per_epoch = math.ceil(n / cfg.batch_size)
    cfg.epochs = max(1, math.ceil(steps / per_epoch))
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        train_diffusion(demos, cfg)
        wall.append(1e3 * (time.perf_counter() - t0) / (cfg.epochs * per_epoch))
        cpu.append(1e3 * (time.thread_time() - c0) / (cfg.epochs * per_epoch))
    return wall, cpu


def main() -> None:
    """Print the sampling and training costs."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", required=True, help="a trained dp policy file")
    parser.add_argument("--env", required=True, help="its task, e.g. SSP/PegTransfer-v0")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--train-steps", type=int, default=500, help="0: skip the training")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--demo-root", default=None)
    parser.add_argument("--gripper", nargs="+", default=["file"],
                        help="gripper_entry settings to time side by side, in turn: file (the "
                        "policy file's), none, or an action index (e.g. --gripper none 4)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for _ in range(args.repeats if len(args.gripper) > 1 else 1):
        for gripper in args.gripper:
            wall, cpu = sampling_ms(args.policy, args.env, args.episodes, gripper)
            print(f"sampling (gripper_entry {gripper}), ms per env step over {args.episodes} "
                  f"episodes: wall min {min(wall):.3f} median {np.median(wall):.3f}; CPU min "
                  f"{min(cpu):.3f} median {np.median(cpu):.3f} (target 2)", flush=True)
    if args.train_steps < 1:
        return
    wall, cpu = training_ms(args.env, args.demo_root, args.train_steps, args.repeats)
    print(f"training, ms per gradient step: wall min {min(wall):.2f}, CPU min {min(cpu):.2f} "
          f"-> 20k steps in {min(cpu) * 20:.0f} s of CPU (target 15 ms, 300 s)")


if __name__ == "__main__":
    main()
