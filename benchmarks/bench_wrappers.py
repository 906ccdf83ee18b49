"""Cost of the safety layer per env step: filter latency and filtered/unfiltered step time.

For each task (the four PSM tasks and PathFollow) and default zone shape, the scripted expert
runs ``--episodes`` seeded episodes twice: on the bare env and under
``SafetyFilterWrapper`` (default options: the shipped position-only model, the env's zones),
alternating bare and filtered episode by episode so that a change of machine load during the
measurement affects both runs alike.
Per filtered step it records

* ``solve``: ``info["safety"]["solve_time"]`` (the filter's own timer: rows and QP);
* ``overhead``: wall time of the wrapper's ``step`` minus the wall time of the env's ``step``
  inside it (measured by a timing wrapper just inside the filter): everything the layer adds,
  state read-out, model evaluation, rows, QP, info;

and, on both runs, the wall time of ``env.step`` as the agent sees it (``env in filt``: the
env's own step inside the filter, which differs from the bare run's where the filtered
trajectory differs, e.g. sliding along a zone). ``ratio`` is the mean
filtered step time over the mean unfiltered step time, ``med`` the same with medians (less
sensitive to preemption on a loaded machine; issue 5 targets: median filter latency under 0.5 ms,
ratio under 1.5). Resets are not timed, nor a few filtered steps before the first case
(:func:`warm_up`: the filter's compiled kernels are compiled or loaded on a process's first
filtered step). The filtered and the bare run follow different trajectories where the filter
intervenes; ``interv`` is the share of filtered steps
where it did, ``qp`` where proxsuite ran (not the closed form), ``esc`` where the wrapper's
deadlock escape steered the nominal (if it has one), ``succ`` the success rate (filtered /
bare) and ``coll`` the collision steps (filtered / bare).

Then (``--vector N``, 0 to skip) the batched :class:`~ssp_gym.wrappers.vector.VectorSafetyFilter`
on ``N`` synchronous NeedleReach sub-envs with the expert: the time of its one batched filter
call per step against the sum of the ``N`` per-sub-env wrappers' solve times on the same run.

Then (``--bimanual``, default on) the filter over both arms on the two-arm tasks against the
single-arm filter (NeedlePick, the model both use), side by side: filtered expert episodes of
the two alternate episode by episode; ``ratio`` is the two-arm filtered step over the
single-arm filtered step (mean and median; target at most 2.5), ``overhead`` the same for the
layer's own part.

Run: ``python benchmarks/bench_wrappers.py [--episodes 3] [--nogo sphere cylinder] [--vector 8]
[--no-bimanual]``
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.envs.registration import TASKS as TASK_TABLE
from ssp_gym.envs.registration import task_name
from ssp_gym.wrappers import SafetyFilterWrapper

TASKS = [t.env_id for t in TASK_TABLE if t.n_arms == 1]
TWO_ARM_TASKS = [t.env_id for t in TASK_TABLE if t.n_arms > 1]
#: The single-arm task whose shipped model drives each arm of the two-arm tasks.
ONE_ARM_REFERENCE = "SSP/NeedlePick-v0"


class _StepTimer(gym.Wrapper):
    """Records the wall time of the wrapped env's ``step`` (placed just inside the filter)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last = 0.0

    def step(self, action: Any):
        t0 = time.perf_counter()
        out = self.env.step(action)
        self.last = time.perf_counter() - t0
        return out


@dataclass
class Run:
    """Per-step timings (seconds) and outcomes of one configuration."""

    step: list[float] = field(default_factory=list)
    solve: list[float] = field(default_factory=list)
    overhead: list[float] = field(default_factory=list)
    inner: list[float] = field(default_factory=list)
    interventions: int = 0
    qp_solves: int = 0
    escapes: int = 0
    successes: int = 0
    collisions: int = 0
    episodes: int = 0


def _episode(env: gym.Env, seed: int, out: Run, timer: _StepTimer | None) -> None:
    """One seeded expert episode, its steps timed into ``out`` (``timer``: the filtered run's
    timing wrapper just inside the filter, ``None`` for the bare env)."""
    obs, _ = env.reset(seed=seed)
    done = False
    success = False
    while not done:
        action = env.unwrapped.oracle_action(obs)
        t0 = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(action)
        wall = time.perf_counter() - t0
        out.step.append(wall)
        if timer is not None:
            out.solve.append(float(info["safety"]["solve_time"]))
            out.overhead.append(wall - timer.last)
            out.inner.append(timer.last)
            out.interventions += int(bool(info["safety"]["intervened"]))
            out.qp_solves += int(info["safety"].get("qp_status") != "closed_form")
            out.escapes += int(bool(info["safety"].get("deadlock_escape", False)))
        out.collisions += int(bool(info.get("collision", False)))
        success = success or bool(info.get("is_success", False))
        done = terminated or truncated
    out.successes += int(success)
    out.episodes += 1


def run(env_id: str, nogo: str, episodes: int, filtered: bool) -> Run:
    """The expert for ``episodes`` seeded episodes, with or without the filter."""
    base = gym.make(env_id, nogo=nogo)
    timer = _StepTimer(base) if filtered else None
    env: gym.Env = SafetyFilterWrapper(timer, record_timing=True) if timer is not None else base
    out = Run()
    try:
        for ep in range(episodes):
            _episode(env, ep, out, timer)
    finally:
        env.close()
    return out


def warm_up(nogo: str) -> None:
    """A few untimed filtered steps: the filter's compiled kernels (``ssp_gym.kernels``) are
    compiled, or loaded from numba's cache, on a process's first filtered step, which would
    otherwise land in the first case's times (and dominate its mean)."""
    env = SafetyFilterWrapper(gym.make(TASKS[0], nogo=nogo))
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            obs, *_ = env.step(env.unwrapped.oracle_action(obs))
    finally:
        env.close()


def _alternate(first: tuple[gym.Env, _StepTimer | None], second: tuple[gym.Env, _StepTimer | None],
               episodes: int) -> tuple[Run, Run]:
    """Seeded expert episodes of two envs (each with its timing wrapper, ``None`` for a bare
    env), alternating episode by episode (``first`` first), so that a change of machine load
    during the measurement affects both alike."""
    runs = (Run(), Run())
    try:
        for ep in range(episodes):
            for (env, timer), out in zip((first, second), runs):
                _episode(env, ep, out, timer)
    finally:
        first[0].close()
        second[0].close()
    return runs


def _filtered(env_id: str, nogo: str) -> tuple[gym.Env, _StepTimer]:
    timer = _StepTimer(gym.make(env_id, nogo=nogo))
    return SafetyFilterWrapper(timer, record_timing=True), timer


def run_pair(env_id: str, nogo: str, episodes: int) -> tuple[Run, Run]:
    """:func:`run` bare and filtered, alternating episode by episode (bare first)."""
    return _alternate((gym.make(env_id, nogo=nogo), None), _filtered(env_id, nogo), episodes)


def run_bimanual(env_id: str, nogo: str, episodes: int) -> tuple[Run, Run]:
    """Filtered expert episodes on :data:`ONE_ARM_REFERENCE` and on the two-arm ``env_id``,
    alternating episode by episode (single-arm first)."""
    return _alternate(_filtered(ONE_ARM_REFERENCE, nogo), _filtered(env_id, nogo), episodes)


def run_vector(n: int, nogo: str, steps: int) -> tuple[list[float], list[float], float]:
    """Batched filter call time per step, and the summed per-env solve times, for ``n``
    sub-envs (expert actions, the same seeds on both sides); and the largest action gap."""
    from ssp_gym.wrappers.vector import VectorSafetyFilter

    def make(wrapped: bool) -> gym.vector.SyncVectorEnv:
        wrappers = [partial(SafetyFilterWrapper, record_timing=True)] if wrapped else None
        return gym.make_vec("SSP/NeedleReach-v0", num_envs=n, vectorization_mode="sync",
                            wrappers=wrappers, nogo=nogo)

    ref, batched = make(True), VectorSafetyFilter(make(False), record_timing=True)
    per_env, batch = [], []
    try:
        obs, _ = batched.reset(seed=0)
        ref.reset(seed=0)
        subs = batched.env.envs
        for _ in range(steps):
            act = np.stack([subs[i].unwrapped.oracle_action(
                {k: v[i] for k, v in obs.items()}) for i in range(n)])
            obs, _, _, _, info = batched.step(act)
            _, _, _, _, info_r = ref.step(act)
            batch.append(float(info["safety"]["solve_time"][0]))
            if "safety" in info_r:
                per_env.append(float(np.sum(info_r["safety"]["solve_time"])))
    finally:
        ref.close()
        batched.close()
    return batch, per_env


def _ms(values: list[float], q: float) -> float:
    return 1e3 * float(np.percentile(values, q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6,
                        help="seeded episodes per case (default 6; with 3 the ratio is noisy: "
                        "one row of an idle 3-episode run reached 1.57 where 6-episode runs "
                        "stayed under 1.35)")
    parser.add_argument("--nogo", nargs="+", default=["sphere", "cylinder"],
                        choices=["sphere", "cylinder"], help="default zone shapes")
    parser.add_argument("--tasks", nargs="+", default=TASKS, help="env ids")
    parser.add_argument("--vector", type=int, default=8, help="sub-envs for the batched part")
    parser.add_argument("--bimanual", action=argparse.BooleanOptionalAction, default=True,
                        help="the two-arm filter against the single-arm one (default: on)")
    parser.add_argument("--only-bimanual", action="store_true",
                        help="only the two-arm part")
    args = parser.parse_args()
    if args.only_bimanual:
        args.tasks, args.vector, args.bimanual = [], 0, True
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; "
          f"{args.episodes} expert episodes per case; times in ms")
    head = (f"{'task':14s} {'zone':8s} {'solve med':>9s} {'p99':>6s} {'overhd med':>10s} "
            f"{'p99':>6s} {'mean':>6s} {'step bare':>9s} {'env in filt':>11s} {'step filt':>9s} "
            f"{'ratio':>6s} {'med':>5s} {'interv':>6s} {'qp':>5s} {'esc':>5s} {'succ f/b':>8s} "
            f"{'coll f/b':>8s}")
    print(head)
    print("-" * len(head))
    worst_ratio, worst_median = 0.0, 0.0
    for nogo in args.nogo:
        warm_up(nogo)
    for env_id in args.tasks:
        for nogo in args.nogo:
            bare, filt = run_pair(env_id, nogo, args.episodes)
            ratio = float(np.mean(filt.step) / np.mean(bare.step))
            ratio_med = float(np.median(filt.step) / np.median(bare.step))
            worst_ratio = max(worst_ratio, ratio)
            worst_median = max(worst_median, _ms(filt.overhead, 50))
            name = task_name(env_id)
            print(
                f"{name:14s} {nogo:8s} {_ms(filt.solve, 50):9.3f} {_ms(filt.solve, 99):6.3f} "
                f"{_ms(filt.overhead, 50):10.3f} {_ms(filt.overhead, 99):6.3f} "
                f"{1e3 * np.mean(filt.overhead):6.3f} "
                f"{1e3 * np.mean(bare.step):9.3f} {1e3 * np.mean(filt.inner):11.3f} "
                f"{1e3 * np.mean(filt.step):9.3f} "
                f"{ratio:6.2f} {ratio_med:5.2f} {filt.interventions / len(filt.step):6.1%} "
                f"{filt.qp_solves / len(filt.step):5.1%} {filt.escapes / len(filt.step):5.1%} "
                f"{filt.successes:>3d}/{bare.successes:<3d}  "
                f"{filt.collisions:>3d}/{bare.collisions:<3d}"
            )
    print(f"\nworst median overhead {worst_median:.3f} ms (target < 0.5), "
          f"worst step-time ratio {worst_ratio:.2f} (target < 1.5)")
    if args.bimanual:
        print(f"\ntwo arms against one ({ONE_ARM_REFERENCE}), filtered expert, "
              f"{args.episodes} alternating episodes each; times in ms")
        print(f"{'task':14s} {'zone':8s} {'step 1 arm med':>14s} {'2 arms med':>10s} "
              f"{'ratio med':>9s} {'ratio mean':>10s} {'overhd 1 med':>12s} {'2 med':>7s} "
              f"{'ratio':>6s} {'coll 1/2':>8s}")
        worst = 0.0
        for env_id in TWO_ARM_TASKS:
            for nogo in args.nogo:
                one, two = run_bimanual(env_id, nogo, args.episodes)
                r_med = float(np.median(two.step) / np.median(one.step))
                r_mean = float(np.mean(two.step) / np.mean(one.step))
                r_over = float(np.median(two.overhead) / np.median(one.overhead))
                worst = max(worst, r_med, r_mean)
                print(f"{task_name(env_id):14s} {nogo:8s} {_ms(one.step, 50):14.3f} "
                      f"{_ms(two.step, 50):10.3f} {r_med:9.2f} {r_mean:10.2f} "
                      f"{_ms(one.overhead, 50):12.3f} {_ms(two.overhead, 50):7.3f} "
                      f"{r_over:6.2f} {one.collisions:>3d}/{two.collisions:<3d}")
        print(f"worst two-arm / one-arm filtered step ratio {worst:.2f} (target <= 2.5)")
    if args.vector > 0:
        print(f"\nbatched filter, {args.vector} NeedleReach sub-envs, expert, 150 steps "
              "(the per-env wrappers' trajectories may drift apart from the batched run's)")
        for nogo in args.nogo:
            batch, per_env = run_vector(args.vector, nogo, 150)
            print(f"  {nogo:8s} one batched call: median {_ms(batch, 50):.3f} ms, p99 "
                  f"{_ms(batch, 99):.3f} ms; {args.vector} single calls summed: median "
                  f"{_ms(per_env, 50):.3f} ms, p99 {_ms(per_env, 99):.3f} ms")


if __name__ == "__main__":
    main()
