"""DEX training time against the env's own speed, side by side in one run.

Usage::

    python benchmarks/bench_dex.py [--env SSP/NeedleReach-v0] [--steps 5000] [--demos 100]
                                   [--repeats 3] [--n-envs 1 [2 ...]] [--vec-env subproc]
                                   [--compare REV]
    python benchmarks/bench_dex.py --knn [--env ...] [--demos 100] [--repeats 3]

Each repeat measures, in fresh processes on one torch thread, one after the other:

- ``scripted``: ``--steps`` env steps of the scripted expert (``oracle_action``), resets
  included;
- ``dex``: ``ssp_gym.policies.train_policy("dex", ...)`` for ``--steps`` env steps from an
  empty demonstration store and output directory, so the collection of the ``--demos``
  demonstrations is included (no periodic or final evaluation, no checkpoints).

It prints both times (best/median over the repeats) and their ratio ``dex / scripted`` (the
issue's target: at most 8 for 5k steps), by the wall clock and by CPU time (on cores shared with
other jobs the wall clock also counts the waits for a core). The CPU time is the measuring
process's own plus its reaped children's; ``SubprocVecEnv`` workers are started by
multiprocessing's forkserver and are not in it, so compare ``--n-envs`` by the wall clock.
Several ``--n-envs`` values are measured one after the other in each repeat (``--vec-env``:
SB3's ``SubprocVecEnv`` or ``DummyVecEnv``).
``--compare REV`` runs the ``dex`` measurement (one env) also with the code of git revision
``REV`` (exported with ``git archive``), alternating old and new repeat by repeat, and prints
the speed-up old/new. ``--knn`` times the expert's neighbour search alone (``knn_speed``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def _cpu() -> float:
    own = time.process_time()
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own + kids.ru_utime + kids.ru_stime


def scripted_seconds(env_id: str, steps: int) -> tuple[float, float]:
    """Wall and CPU seconds of ``steps`` scripted-expert env steps (resets included)."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401

    env = gym.make(env_id)
    try:
        t0, c0 = time.perf_counter(), _cpu()
        obs, _ = env.reset(seed=0)
        episode = 0
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(env.unwrapped.oracle_action(obs))
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=episode)
        return time.perf_counter() - t0, _cpu() - c0
    finally:
        env.close()


def dex_seconds(env_id: str, steps: int, demos: int, n_envs: int, vec_env: str
                ) -> tuple[float, float]:
    """Wall and CPU seconds of a DEX training of ``steps`` env steps, demonstration collection
    included."""
    import inspect

    from ssp_gym.policies import train_policy

    extra: dict[str, Any] = {}
    if n_envs != 1:
        if "n_envs" not in inspect.signature(train_policy).parameters:
            raise SystemExit("this revision's train_policy has no n_envs")
        extra["n_envs"] = n_envs
        extra["vec_env"] = vec_env
    with tempfile.TemporaryDirectory(prefix="bench-dex-") as tmp:
        t0, c0 = time.perf_counter(), _cpu()
        train_policy("dex", env_id, steps=steps, demos=demos, seed=0, out=Path(tmp) / "out",
                     eval_every=0, checkpoint_every=0, final_episodes=0,
                     demo_root=Path(tmp) / "demos", progress=False, threads=1,
                     resume_every=0, **extra)
        return time.perf_counter() - t0, _cpu() - c0


def knn_speed(env_id: str, demos: int, repeats: int) -> None:
    """Time DEX's expert neighbour search (``DemoExpert``: k = 5 over every demonstration
    state, 2 x 128 queries per update) with the project's KD-tree (sliding-midpoint splits,
    64-point leaves, one query of 256 states) against scipy's default build and against the
    same splits with scipy's 16-point leaves (two queries of 128), alternating, on
    demonstration states plus Gaussian noise of 0, 0.1, 0.5 and 1 (normalised units; a replay
    minibatch lies near the demonstrations early and farther away as the policy explores:
    half of the queries a NeedlePick run made between 24k and 30k env steps lie more than 1.2
    from their nearest demonstration state), and check that all find the same neighbours."""
    import numpy as np
    from scipy.spatial import cKDTree

    from ssp_gym.policies.demos import demonstrations
    from ssp_gym.policies.dex import DemoExpert

    with tempfile.TemporaryDirectory(prefix="bench-dex-knn-") as tmp:
        expert = DemoExpert.from_demonstrations(demonstrations(env_id, demos, root=tmp))
    data = expert.tree.data
    trees = {"scipy default": cKDTree(data),
             "16-point leaves": cKDTree(data, balanced_tree=False, compact_nodes=False),
             "project": expert.tree}
    rng = np.random.default_rng(0)
    print(f"{env_id}: {data.shape[0]} demonstration states of {data.shape[1]} dims; ms per "
          "update (2 x 128 queries), best / median over repeats")
    for noise in (0.0, 0.1, 0.5, 1.0):
        q = data[rng.integers(0, len(data), 256)] + rng.normal(0, noise, (256, data.shape[1]))
        times: dict[str, list[float]] = {k: [] for k in trees}
        for _ in range(repeats):
            for name, tree in trees.items():
                t0 = time.perf_counter()
                if name == "project":
                    tree.query(q, k=5)
                else:
                    tree.query(q[:128], k=5)
                    tree.query(q[128:], k=5)
                times[name].append(1e3 * (time.perf_counter() - t0))
        ref, *others = (t.query(q, k=5) for t in trees.values())
        same = all(np.array_equal(ref[1], o[1]) and np.array_equal(ref[0], o[0])
                   for o in others)
        a, b, c = times["scipy default"], times["16-point leaves"], times["project"]
        print(f"noise {noise:3.1f}: scipy default {min(a):6.2f} / {statistics.median(a):6.2f}, "
              f"16-point leaves {min(b):6.2f} / {statistics.median(b):6.2f}, "
              f"project {min(c):6.2f} / {statistics.median(c):6.2f}; speed-up over the "
              f"default {min(a) / min(c):4.2f} / {statistics.median(a) / statistics.median(c):4.2f}"
              f", over 16-point leaves {min(b) / min(c):4.2f} / "
              f"{statistics.median(b) / statistics.median(c):4.2f}; identical neighbours and "
              f"distances: {same}")


def _run(code_root: Path, what: str, args: argparse.Namespace, n_envs: int = 1
         ) -> tuple[float, float]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", what, "--env", args.env,
           "--steps", str(args.steps), "--demos", str(args.demos), "--n-envs", str(n_envs),
           "--vec-env", args.vec_env]
    env = {**os.environ, "PYTHONPATH": str(code_root), "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{what} with {code_root} failed:\n{res.stderr[-3000:]}")
    wall, cpu = json.loads(res.stdout.strip().splitlines()[-1])
    return float(wall), float(cpu)


def _fmt(xs: list[float]) -> str:
    return f"{min(xs):7.1f} / {statistics.median(xs):<7.1f}"


def _ratio(a: list[float], b: list[float]) -> str:
    return f"{min(a) / min(b):5.2f} / {statistics.median(a) / statistics.median(b):<5.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="SSP/NeedleReach-v0")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--demos", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1])
    parser.add_argument("--vec-env", choices=["subproc", "dummy"], default="subproc")
    parser.add_argument("--compare", metavar="REV", default=None)
    parser.add_argument("--knn", action="store_true",
                        help="time the expert's neighbour search alone (see knn_speed)")
    parser.add_argument("--worker", choices=["scripted", "dex"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if min(args.steps, args.demos, args.repeats, *args.n_envs) < 1:
        raise SystemExit("--steps, --demos, --repeats and --n-envs must be >= 1")
    if args.knn:
        knn_speed(args.env, args.demos, args.repeats)
        return
    if args.worker == "scripted":
        print(json.dumps(scripted_seconds(args.env, args.steps)))
        return
    if args.worker == "dex":
        print(json.dumps(dex_seconds(args.env, args.steps, args.demos, args.n_envs[0],
                                     args.vec_env)))
        return
    times: dict[str, list[tuple[float, float]]] = {"scripted": [], "dex_old": []}
    times.update({f"dex{n}": [] for n in args.n_envs})
    with tempfile.TemporaryDirectory(prefix="bench-dex-code-") as tmp:
        rev = None
        if args.compare:
            rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.compare],
                                 capture_output=True, text=True, check=True).stdout.strip()
            archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "ssp_gym"],
                                     capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        for _ in range(args.repeats):
            times["scripted"].append(_run(REPO, "scripted", args))
            for n in args.n_envs:
                times[f"dex{n}"].append(_run(REPO, "dex", args, n))
            if rev:
                times["dex_old"].append(_run(Path(tmp), "dex", args))  # one env
    print(f"{args.env}, {args.steps} env steps, {args.demos} demonstrations, "
          f"{args.repeats} repeats ({args.vec_env} VecEnv for n_envs > 1); seconds best / median,"
          " wall clock | CPU time")

    def row(label: str, key: str, ref: str | None = None) -> None:
        wall = [t[0] for t in times[key]]
        cpu = [t[1] for t in times[key]]
        line = f"{label:28s} {_fmt(wall)} | {_fmt(cpu)}"
        if ref:
            rw = [t[0] for t in times[ref]]
            rc = [t[1] for t in times[ref]]
            line += f"   ratio to {ref}: {_ratio(wall, rw)} | {_ratio(cpu, rc)}"
        print(line)

    row("scripted expert steps", "scripted")
    for n in args.n_envs:
        row(f"DEX, n_envs {n} (demos incl.)", f"dex{n}", "scripted")
    if rev:
        times["new"] = times[f"dex{args.n_envs[0]}"]
        row(f"DEX at {rev}", "dex_old", "new")
    print("(target: DEX / scripted <= 8)")


if __name__ == "__main__":
    main()
