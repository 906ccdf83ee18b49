"""What the safety layer adds to one env step, for side-by-side comparisons of two checkouts.

The scripted expert runs ``--episodes`` seeded episodes under ``SafetyFilterWrapper`` (default
options) on each case; per step it records the wall time of the wrapper's ``step`` minus that of
the env's ``step`` inside it (a timing wrapper just inside the filter): state read-out, the
dynamics model and its Jacobians, the barrier evaluation at the measured state, the rows, the
QP, the deadlock escape, the bound adaptation and the info. It prints the median per case, in
microseconds, one line per run. The workload is the same in every run (seeded episodes, the same
code path on both sides as long as the filtered actions agree), so alternating runs of two
checkouts and taking the minimum per case over the runs compares the code, not the machine's
load::

    for r in 1 2 3 4 5; do
      PYTHONPATH=/path/to/old taskset -c 1 python benchmarks/bench_overhead.py --label old
      PYTHONPATH=$PWD taskset -c 1 python benchmarks/bench_overhead.py --label new
    done

(``git worktree add --detach /path/to/old REV`` gives the old checkout.)

``--clock cpu`` times with the process's CPU clock (``time.process_time``) instead of the wall
clock: on a machine shared with other jobs, time spent descheduled then counts on neither side
(use it when the load is high; it still includes the cache effects of the other jobs).

``--replay`` times the filter alone: the expert's episodes are recorded once through the filter,
then replayed through it ``--repeats`` times with the env's ``step`` replaced by the recorded
outputs (a wrapper just inside the filter returns them), so every repeat does the filter's work
on the same states and nothing else; it prints the fastest repeat's mean per step. Of the three
modes it is the least sensitive to other jobs on the machine (a repeat is a few milliseconds).

``--vector N`` measures :class:`~ssp_gym.wrappers.VectorSafetyFilter` instead: ``N``
synchronous NeedleReach sub-envs (default cylinder) with the expert, the wall time of the
filter's ``step`` minus that of the vector env's ``step`` inside it, per sub-env (median over
the steps). ``--plain`` filters without the deadlock escape (the only setting a checkout before
the filter core accepts for the vector filter, so both sides do the same work); without it
each checkout runs its defaults.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.wrappers import SafetyFilterWrapper, VectorSafetyFilter

CASES = (("SSP/NeedleReach-v0", "cylinder"), ("SSP/NeedlePick-v0", "sphere"),
         ("SSP/GauzeRetrieve-v0", "cylinder"))
#: The clock the steps are timed with (``--clock``).
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter


class _StepTimer(gym.Wrapper):
    """Records the time of the wrapped env's ``step`` (placed just inside the filter)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last = 0.0

    def step(self, action):
        t0 = clock()
        out = self.env.step(action)
        self.last = clock() - t0
        return out


def overhead_us(env_id: str, nogo: str, episodes: int) -> float:
    """Median per-step overhead of the filter (microseconds) over ``episodes`` expert episodes."""
    inner = _StepTimer(gym.make(env_id, nogo=nogo))
    env = SafetyFilterWrapper(inner)
    samples = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        done = False
        while not done:
            action = env.unwrapped.oracle_action(obs)
            t0 = clock()
            obs, _, terminated, truncated, _ = env.step(action)
            samples.append(clock() - t0 - inner.last)
            done = terminated or truncated
    env.close()
    return float(np.median(samples) * 1e6)


class _VecStepTimer(gym.vector.VectorWrapper):
    """Records the wall time of the wrapped vector env's ``step`` (just inside the filter)."""

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        super().__init__(env)
        self.last = 0.0

    def step(self, actions):
        t0 = clock()
        out = self.env.step(actions)
        self.last = clock() - t0
        return out

    def call(self, name, *args, **kwargs):
        return self.env.call(name, *args, **kwargs)

    def get_attr(self, name):
        return self.env.get_attr(name)


def vector_overhead_us(n: int, episodes: int, plain: bool) -> float:
    """Median per-step overhead of the vector filter per sub-env (microseconds)."""
    base = gym.make_vec("SSP/NeedleReach-v0", num_envs=n, vectorization_mode="sync",
                        nogo="cylinder")
    inner = _VecStepTimer(base)
    envs = VectorSafetyFilter(inner, **({"escape_deadlock": False} if plain else {}))
    subs = base.envs
    samples = []
    for ep in range(episodes):
        obs, _ = envs.reset(seed=100 * ep)
        for _ in range(100):
            act = np.stack([subs[i].unwrapped.oracle_action({k: v[i] for k, v in obs.items()})
                            for i in range(n)])
            t0 = clock()
            obs, *_ = envs.step(act)
            samples.append((clock() - t0 - inner.last) / n)
    envs.close()
    return float(np.median(samples) * 1e6)


class _Replay(gym.Wrapper):
    """Records the wrapped env's steps, then returns them again instead of stepping."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.recorded: list = []
        self.replaying = False
        self.k = 0

    def reset(self, **kwargs):
        self.k = 0
        if self.replaying:
            return self.first
        self.first = self.env.reset(**kwargs)
        return self.first

    def step(self, action):
        if self.replaying:
            out = self.recorded[self.k]
            self.k += 1
            return out
        out = self.env.step(action)
        self.recorded.append((out[0], out[1], out[2], out[3], dict(out[4])))
        return out


def replay_us(env_id: str, nogo: str, episodes: int, repeats: int) -> float:
    """The filter's mean time per step on recorded expert steps, fastest of ``repeats``."""
    best = float("inf")
    for ep in range(episodes):
        inner = _Replay(gym.make(env_id, nogo=nogo))
        env = SafetyFilterWrapper(inner)
        obs, _ = env.reset(seed=ep)
        actions, done = [], False
        while not done:
            actions.append(env.unwrapped.oracle_action(obs))
            obs, _, terminated, truncated, _ = env.step(actions[-1])
            done = terminated or truncated
        inner.replaying = True
        times = []
        for _ in range(repeats):
            env.reset(seed=ep)
            t0 = clock()
            for a in actions:
                env.step(a)
            times.append((clock() - t0) / len(actions))
        best = min(best, float(np.mean(sorted(times)[: max(1, repeats // 10)])))
        env.close()
    return best * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--label", default="")
    p.add_argument("--vector", type=int, default=0,
                   help="sub-envs: measure the vector filter instead (module docstring)")
    p.add_argument("--plain", action="store_true", help="vector filter without the escape")
    p.add_argument("--replay", action="store_true", help="the filter alone on recorded steps")
    p.add_argument("--repeats", type=int, default=200, help="replays per episode (--replay)")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                   help="wall (default) or the process's CPU clock (module docstring)")
    args = p.parse_args()
    global clock
    clock = CLOCKS[args.clock]
    if args.vector:
        value = vector_overhead_us(args.vector, args.episodes, args.plain)
        print(f"{args.label} median vector filter overhead per step and sub-env, us "
              f"({args.vector} NeedleReach cylinder sub-envs{', plain' if args.plain else ''}): "
              f"{value:.1f}")
        return
    cases = ", ".join(f"{e.split('/')[1].removesuffix('-v0')} {z}" for e, z in CASES)
    if args.replay:
        values = [replay_us(env_id, nogo, args.episodes, args.repeats) for env_id, nogo in CASES]
        print(f"{args.label} filter per step on replayed expert steps, fastest repeats, us "
              f"({cases}): " + " ".join(f"{v:.1f}" for v in values))
        return
    values = [overhead_us(env_id, nogo, args.episodes) for env_id, nogo in CASES]
    print(f"{args.label} median filter overhead per step, us ({cases}): "
          + " ".join(f"{v:.1f}" for v in values))


if __name__ == "__main__":
    main()
