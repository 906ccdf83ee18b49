"""Benchmark of the dynamics model: training time and fast-route latency.

Prints

1. the wall time of training the default model (one hidden layer of 64, GELU; 200 epochs of
   10-step rollouts, batches of 20, RMSprop 1e-3) on 100 demonstrations of 100 steps: real
   scripted-expert demonstrations of ``--env`` (default ``SSP/NeedleReach-v0``, full 6-D pose
   state, 4-D action) when that env can be made, else synthetic data of the same size and model
   shape (says which);
2. the median and p99 latency of one ``fg`` and one ``fg_jacobian`` call of the fast numpy
   route for a single state (the safety filter's hot path), plus torch's for comparison.

Run: ``python benchmarks/bench_dynamics.py [--env ID] [--epochs 200] [--episodes 100]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch

from ssp_gym.data import Episode
from ssp_gym.dynamics import ControlAffineODE, TrainConfig, coverage, train_dynamics


def _demos(env_id: str, episodes: int, steps: int, seed: int) -> tuple[list[Episode], str]:
    try:
        from ssp_gym.data import collect_demonstrations, load_episodes

        with tempfile.TemporaryDirectory() as root:
            ds = collect_demonstrations(env_id, episodes, max_steps=steps, seed=seed, root=root,
                                        action_noise=0.1, progress=False)
            return load_episodes(ds), f"{env_id} scripted expert (action noise 0.1)"
    except Exception as exc:  # env not available: same-sized synthetic data
        rng = np.random.default_rng(seed)
        eps = []
        for i in range(episodes):
            s = np.zeros((steps + 1, 7))
            s[0, :3] = rng.uniform(-0.05, 0.05, 3)
            a = rng.uniform(-1, 1, (steps, 5))
            v = np.zeros(6)
            for t in range(steps):
                v += 0.6 * (np.r_[0.05 * a[t, :3], 0.0, 0.0, 0.3 * a[t, 3]] - v)
                s[t + 1, :6] = s[t, :6] + 0.1 * v
            eps.append(Episode(s, a, i))
        return eps, f"synthetic lagged pose data ({env_id} unavailable: {exc})"


def _latency(fn, arg, repeats: int) -> tuple[float, float]:
    for _ in range(200):
        fn(arg)
    ts = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(arg)
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6), float(np.percentile(ts, 99) * 1e6)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="SSP/NeedleReach-v0")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=20000)
    args = parser.parse_args()

    t0 = time.perf_counter()
    episodes, source = _demos(args.env, args.episodes + 10, args.steps, seed=0)
    train, fresh = episodes[: args.episodes], episodes[args.episodes :]
    print(f"data: {len(train)} x {args.steps} steps from {source} "
          f"(collected in {time.perf_counter() - t0:.1f} s); torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads available")
    result = train_dynamics(train, ControlAffineODE(), TrainConfig(epochs=args.epochs),
                            progress=False)
    h = result.history
    print(f"training: {args.epochs} epochs, {h.optimizer_steps} optimiser steps, "
          f"{h.seconds:.1f} s ({h.seconds / args.epochs * 1e3:.0f} ms/epoch); "
          f"train loss {h.train_loss[0]:.3g} -> {h.train_loss[-1]:.3g}, "
          f"val {h.val_loss[-1]:.3g}")
    b = result.bounds
    if b is not None:
        print(f"bounds (held-out): E_sdot {b.E_sdot:.4g}, E_s {b.E_s:.4g}; "
              f"e_sdot {np.array2string(b.e_sdot, precision=4)}, "
              f"e_s {np.array2string(b.e_s, precision=5)}")
        cov = coverage(result.model, fresh)
        print(f"coverage on {len(fresh)} fresh episodes: per-dim sdot {cov.sdot_per_dim:.3f}, "
              f"s {cov.s_per_dim:.3f}; L1 sdot {cov.sdot_l1:.3f}, s {cov.s_l1:.3f}")

    model = result.model
    fast = model.numpy()
    s = train[0].observations[5, :6].copy()
    for name, fn in (("fg", fast.fg), ("fg_jacobian", fast.fg_jacobian)):
        med, p99 = _latency(fn, s, args.repeats)
        print(f"fast {name:<12} one state: median {med:6.1f} us, p99 {p99:6.1f} us")
    st = torch.from_numpy(s)

    def torch_fg(x):
        with torch.no_grad():
            return model.fg(x)

    med, p99 = _latency(torch_fg, st, min(args.repeats, 5000))
    print(f"torch fg (no grad)  one state: median {med:6.1f} us, p99 {p99:6.1f} us")


if __name__ == "__main__":
    main()
