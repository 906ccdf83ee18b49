"""A/B timing of the safety filter in two checkouts, made for a machine shared with other jobs.

Two worker processes, one per checkout (``--old`` and ``--new``, each on its own
``PYTHONPATH``), are pinned to one core and driven in strict alternation (the order flips every
round), so both see the same load; the statistics compare their per-round times.

* ``--mode replay`` (default): the per-env filter alone. Each worker records the scripted
  expert's episodes through ``SafetyFilterWrapper`` (two per case, default options), then each
  round replays one case's episodes through it with the env's ``step`` replaced by the recorded
  outputs (``bench_overhead.py``'s ``_Replay``): the filter's work on the same states, nothing
  else. Per case: the 10th percentile and the median of the rounds' mean time per step, and the
  median of the per-round ratios new / old.
* ``--mode vector``: ``VectorSafetyFilter`` over 8 synchronous NeedleReach sub-envs (default
  cylinder), the expert; each round is a 50-step episode, timed as the filter's ``step`` minus
  the vector env's ``step`` inside it, per sub-env (median over the steps). ``--plain`` runs
  both without the deadlock escape.

Run: ``python benchmarks/bench_ab.py --old /path/to/old --new $PWD [--mode vector] [--rounds N]``
(``git worktree add --detach /path/to/old REV`` gives the old checkout).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CASES = (("SSP/NeedleReach-v0", "cylinder"), ("SSP/NeedlePick-v0", "sphere"),
         ("SSP/GauzeRetrieve-v0", "cylinder"))
#: Sub-envs and steps per round of the vector mode.
VECTOR_ENVS, VECTOR_STEPS = 8, 50


def _replay_worker() -> None:
    """Record the cases, then answer each case index on stdin with a replay's us per step."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401  (registers the ids)
    from ssp_gym.wrappers import SafetyFilterWrapper

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_overhead import _Replay  # this folder: the replaying wrapper

    setups = []
    for env_id, nogo in CASES:
        runs = []
        for ep in range(2):
            inner = _Replay(gym.make(env_id, nogo=nogo))
            env = SafetyFilterWrapper(inner)
            obs, _ = env.reset(seed=ep)
            actions, done = [], False
            while not done:
                actions.append(env.unwrapped.oracle_action(obs))
                obs, _, terminated, truncated, _ = env.step(actions[-1])
                done = terminated or truncated
            inner.replaying = True
            runs.append((env, ep, actions))
        setups.append(runs)
    print("ready", flush=True)
    for line in sys.stdin:
        total, steps = 0.0, 0
        for env, ep, actions in setups[int(line)]:
            env.reset(seed=ep)
            t0 = time.perf_counter()
            for a in actions:
                env.step(a)
            total += time.perf_counter() - t0
            steps += len(actions)
        print(total / steps * 1e6, flush=True)


def _vector_worker(plain: bool) -> None:
    """Answer each seed on stdin with one episode's median filter overhead per sub-env (us)."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401  (registers the ids)
    from ssp_gym.wrappers import VectorSafetyFilter

    class Timed(gym.vector.VectorWrapper):
        last = 0.0

        def step(self, actions):
            t0 = time.perf_counter()
            out = self.env.step(actions)
            self.last = time.perf_counter() - t0
            return out

        def call(self, name, *args, **kwargs):
            return self.env.call(name, *args, **kwargs)

        def get_attr(self, name):
            return self.env.get_attr(name)

    n = VECTOR_ENVS
    base = gym.make_vec("SSP/NeedleReach-v0", num_envs=n, vectorization_mode="sync",
                        nogo="cylinder")
    inner = Timed(base)
    envs = VectorSafetyFilter(inner, **({"escape_deadlock": False} if plain else {}))
    print("ready", flush=True)
    for line in sys.stdin:
        obs, _ = envs.reset(seed=int(line))
        samples = []
        for _ in range(VECTOR_STEPS):
            act = np.stack([base.envs[i].unwrapped.oracle_action(
                {k: v[i] for k, v in obs.items()}) for i in range(n)])
            t0 = time.perf_counter()
            obs, *_ = envs.step(act)
            samples.append((time.perf_counter() - t0 - inner.last) / n)
        print(float(np.median(samples)) * 1e6, flush=True)


def _start(path: str, args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=path, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(["taskset", "-c", "0", sys.executable, __file__, *args],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                            stderr=subprocess.DEVNULL)
    if proc.stdout.readline().strip() != "ready":
        raise RuntimeError(f"the worker on {path} did not start")
    return proc


def _ask(proc: subprocess.Popen, value: int) -> float:
    proc.stdin.write(f"{value}\n")
    proc.stdin.flush()
    return float(proc.stdout.readline())


def _summary(name: str, old: list[float], new: list[float]) -> str:
    o, n = np.array(old), np.array(new)
    return (f"{name}: old p10 {np.percentile(o, 10):.1f} median {np.median(o):.1f} | new p10 "
            f"{np.percentile(n, 10):.1f} median {np.median(n):.1f} us | new / old: p10 "
            f"{np.percentile(n, 10) / np.percentile(o, 10):.3f}, per-round median "
            f"{np.median(n / o):.3f} ({len(o)} rounds)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", required=True, help="the old checkout (its PYTHONPATH)")
    p.add_argument("--new", required=True, help="the new checkout (its PYTHONPATH)")
    p.add_argument("--mode", choices=("replay", "vector"), default="replay")
    p.add_argument("--rounds", type=int, default=300)
    p.add_argument("--plain", action="store_true", help="vector mode without the escape")
    args = p.parse_args()
    worker = ["_replay"] if args.mode == "replay" else ["_vector", "1" if args.plain else "0"]
    procs = {"old": _start(args.old, worker), "new": _start(args.new, worker)}
    items = range(len(CASES)) if args.mode == "replay" else [0]
    times: dict[str, list[list[float]]] = {k: [[] for _ in items] for k in procs}
    try:
        for r in range(args.rounds):
            for c in items:
                for key in (("old", "new") if (r + c) % 2 == 0 else ("new", "old")):
                    times[key][c].append(_ask(procs[key], c if args.mode == "replay"
                                              else 100 * r))
    finally:
        for proc in procs.values():
            proc.stdin.close()
            proc.wait()
    print(f"load average {os.getloadavg()[0]:.2f}; mode {args.mode}"
          + (" (plain)" if args.plain else ""))
    for c in items:
        name = (f"{CASES[c][0].split('/')[1].removesuffix('-v0')} {CASES[c][1]}"
                if args.mode == "replay" else f"{VECTOR_ENVS} sub-envs, per sub-env")
        print(_summary(name, times["old"][c], times["new"][c]))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_replay":
        _replay_worker()
    elif len(sys.argv) > 1 and sys.argv[1] == "_vector":
        _vector_worker(sys.argv[2] == "1")
    else:
        main()
