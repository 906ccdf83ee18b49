"""Speed of the robust CBF-QP safety filter (one step, and batched for a vector env).

Setting: 6-D pose state, 4-D motion action, three barriers (a sphere and a cylinder no-go zone,
and the task-space barrier over 10,000 demonstration states), robust rows with per-dimension
``e_sdot`` and ``e_s`` and the zero-order-hold drift over ``dt``, dynamics given as arrays
``f, g, df/ds, dg/ds`` (as the Neural ODE's numpy route returns them). States are safe; half of
them sit within 3 mm of the sphere with the nominal action heading straight into it, so a good
share of the steps has an active constraint. The timings of the steps where proxsuite ran and of
those settled in closed form are printed separately, for both single-step solvers
(``solver="proxsuite"``, the default, and ``solver="auto"``). A rollout (consecutive states
1 mm outside the sphere, every step filtered) follows, then the batched filter for ``--batch``
systems with both batched backends.

The filter **as deployed** follows (``--deployed-envs``, 0 skips it): the scripted expert on
``SSP/NeedleReach-v0`` with a sphere zone, stepped through
:class:`~ssp_gym.wrappers.SafetyFilterWrapper` over one real env and through
:class:`~ssp_gym.wrappers.VectorSafetyFilter` over a synchronous vector env of real sub-envs
(the dynamics model call, the barriers built from the sub-envs' zones and the QP included),
each against the same env unfiltered, in alternating blocks of steps; it prints the time per
control step (median over blocks), the filter's share of it, and the filter's own
``info["safety"]["solve_time"]``; ``--deployed-clock cpu`` times the steps with the process's
CPU time (on shared cores the wall clock also counts the waits for a core).

Run: ``python benchmarks/bench_filter.py [--steps 5000] [--batch 64] [--deployed-envs 8]``
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import numpy as np

from ssp_gym.safety import BatchSafetyFilter, Cylinder, SafetyFilter, Sphere, TaskSpaceBarrier


def make_filter(rng: np.random.Generator, solver: str = "proxsuite") -> SafetyFilter:
    demos = np.concatenate(
        [rng.uniform(-0.1, 0.1, (10_000, 3)), rng.uniform(-0.5, 0.5, (10_000, 3))], axis=1
    )
    barriers = [
        Sphere([0.03, 0.0, 0.0], 0.02),
        Cylinder([-0.03, 0.02, 0.0], [0.0, 0.0, 1.0], 0.015, 0.06),
        TaskSpaceBarrier(demos, radius=0.5, scale=[10.0, 10.0, 10.0, 1.0, 1.0, 1.0]),
    ]
    return SafetyFilter(
        barriers,
        -np.ones(4),
        np.ones(4),
        gamma=10.0,
        e_sdot=np.full(6, 1e-3),
        e_s=np.full(6, 2e-4),
        dt=0.01,
        n_state=6,
        solver=solver,
    )


def problems(rng: np.random.Generator, n: int, zones=None):
    s = np.concatenate([rng.uniform(-0.06, 0.06, (n, 3)), rng.uniform(-0.3, 0.3, (n, 3))], 1)
    if zones is not None:  # a deployed filter runs at safe states: redraw those inside a zone
        inside = np.any([z.value(s) < 0 for z in zones], axis=0)
        while inside.any():
            k = int(inside.sum())
            s[inside, :3] = rng.uniform(-0.06, 0.06, (k, 3))
            inside = np.any([z.value(s) < 0 for z in zones], axis=0)
    f = rng.normal(0, 1e-3, (n, 6))
    g = np.zeros((n, 6, 4))
    g[:, [0, 1, 2, 5], [0, 1, 2, 3]] = 0.02  # dx, dy, dz, dyaw
    g += rng.normal(0, 1e-3, g.shape)
    df = rng.normal(0, 1e-3, (n, 6, 6))
    dg = rng.normal(0, 1e-4, (n, 6, 4, 6))
    a_des = rng.uniform(-1, 1, (n, 4))
    if zones is not None:
        # half of the systems sit within 3 mm of the sphere and head straight into it
        half = rng.random(n) < 0.5
        k = int(half.sum())
        sph = zones[0]
        d = rng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        s[half, :3] = sph.center + (sph.radius + rng.uniform(1e-4, 3e-3, (k, 1))) * d
        a_des[half, :3] = -d
    return s, a_des, f, g, df, dg


def stats(times: np.ndarray) -> str:
    return f"median {np.median(times) * 1e6:8.1f} us   p99 {np.percentile(times, 99) * 1e6:8.1f} us"


def _expert_actions(vec: Any, obs: dict[str, np.ndarray]) -> np.ndarray:
    """The scripted expert's action of every sub-env of a synchronous vector env."""
    return np.stack([e.unwrapped.oracle_action({k: v[i] for k, v in obs.items()})
                     for i, e in enumerate(vec.envs)])


def deployed(n_envs: int, blocks: int, block_steps: int, seed: int, clock: str = "wall"
             ) -> None:
    """Time the filter wrappers over real envs against the same envs unfiltered."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401
    from ssp_gym.wrappers import SafetyFilterWrapper, VectorSafetyFilter

    env_id, nogo = "SSP/NeedleReach-v0", "sphere"
    now = time.perf_counter if clock == "wall" else time.process_time

    def single_pair() -> tuple[Any, Any]:
        return gym.make(env_id, nogo=nogo), SafetyFilterWrapper(gym.make(env_id, nogo=nogo),
                                                                  record_timing=True)

    def vector_pair() -> tuple[Any, Any]:
        def make() -> Any:
            return gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="sync", nogo=nogo)
        return make(), VectorSafetyFilter(make(), record_timing=True)

    for label, (bare, filtered), vector in (
        ("SafetyFilterWrapper, 1 env", single_pair(), False),
        (f"VectorSafetyFilter, {n_envs} sub-envs", vector_pair(), True),
    ):
        obs = {"bare": bare.reset(seed=seed)[0], "filtered": filtered.reset(seed=seed)[0]}
        per_step: dict[str, list[float]] = {"bare": [], "filtered": []}
        solve: list[float] = []
        intervened = 0
        for _ in range(blocks):
            for name, env in (("bare", bare), ("filtered", filtered)):
                t_block = 0.0
                for _ in range(block_steps):
                    o = obs[name]
                    a = (_expert_actions(env.unwrapped, o) if vector
                         else env.unwrapped.oracle_action(o))
                    t0 = now()
                    o, _, term, trunc, info = env.step(a)
                    t_block += now() - t0
                    if name == "filtered":
                        st = np.atleast_1d(info["safety"]["solve_time"])
                        solve.append(float(st[0]))
                        intervened += int(np.sum(info["safety"]["intervened"]))
                    if not vector and (term or trunc):
                        o, _ = env.reset()
                    obs[name] = o
                per_step[name].append(t_block / block_steps)
        b, f_ = np.median(per_step["bare"]), np.median(per_step["filtered"])
        n_sys = n_envs if vector else 1
        print(f"deployed, {label} ({blocks} x {block_steps} steps, NeedleReach, sphere, "
              f"{clock} clock): "
              f"{b * 1e3:7.2f} ms/step bare, {f_ * 1e3:7.2f} ms/step filtered, filter "
              f"{(f_ - b) * 1e6 / n_sys:8.1f} us per env step ({(f_ - b) / f_:.0%} of the "
              f"filtered step); solve_time median {np.median(solve) * 1e6:8.1f} us per call; "
              f"intervened on {intervened / (blocks * block_steps * n_sys):.0%}")
        bare.close()
        filtered.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--deployed-envs", type=int, default=8,
                    help="sub-envs of the deployed vector filter (0: skip the deployed part)")
    ap.add_argument("--deployed-blocks", type=int, default=6)
    ap.add_argument("--deployed-block-steps", type=int, default=100)
    ap.add_argument("--only-deployed", action="store_true", help="run only the deployed part")
    ap.add_argument("--deployed-clock", choices=["wall", "cpu"], default="wall")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    load = os.getloadavg()[0]
    print(f"{os.cpu_count()} CPUs, load average {load:.2f} (timings are wall clock; other")
    print("processes on the machine inflate them)")
    if args.only_deployed:
        if args.deployed_envs > 0:
            deployed(args.deployed_envs, args.deployed_blocks, args.deployed_block_steps,
                     args.seed, args.deployed_clock)
        return

    zones = make_filter(np.random.default_rng(args.seed)).barriers[:2]
    s, a_des, f, g, df, dg = problems(rng, args.steps, zones)
    for solver in ("proxsuite", "auto"):
        filt = make_filter(np.random.default_rng(args.seed), solver)
        for i in range(200):  # warm-up
            filt.filter_arrays(s[i], a_des[i], f[i], g[i], df[i], dg[i])
        times = np.empty(args.steps)
        solved = np.zeros(args.steps, dtype=bool)
        inter = 0
        status: dict[str, int] = {}
        for i in range(args.steps):
            t0 = time.perf_counter()
            res = filt.filter_arrays(s[i], a_des[i], f[i], g[i], df[i], dg[i])
            times[i] = time.perf_counter() - t0
            solved[i] = res.qp_status != "closed_form"
            inter += res.intervened
            status[res.status] = status.get(res.status, 0) + 1
        print(f"single step, solver={solver!r} (3 barriers, 4-D action, robust rows, arrays):")
        print(f"  all steps: {stats(times)}")
        if solved.any():
            print(f"  steps where proxsuite ran ({solved.mean():.0%}): {stats(times[solved])}")
        if (~solved).any():
            print(
                f"  steps settled in closed form ({1 - solved.mean():.0%}): {stats(times[~solved])}"
            )
        print(f"  intervened on {inter / args.steps:.0%} of steps, status {status}")

    # a rollout: consecutive states (a circle 1 mm outside the sphere, slowly turning angles);
    # the task-space barrier then mostly reuses its cached nearest demonstration
    t = np.linspace(0.0, 1.0, args.steps)
    roll = np.zeros((args.steps, 6))
    roll[:, 0] = 0.03 + 0.021 * np.cos(2 * np.pi * t)
    roll[:, 1] = 0.021 * np.sin(2 * np.pi * t)
    roll[:, 3:] = 0.1 * np.sin(t[:, None] * np.arange(1, 4))
    toward = np.zeros((args.steps, 4))
    toward[:, :3] = (zones[0].center - roll[:, :3]) / 0.021  # head into the sphere
    for solver in ("proxsuite", "auto"):
        filt = make_filter(np.random.default_rng(args.seed), solver)
        times = np.empty(args.steps)
        inter = 0
        for i in range(args.steps):
            t0 = time.perf_counter()
            res = filt.filter_arrays(roll[i], toward[i], f[i], g[i], df[i], dg[i])
            times[i] = time.perf_counter() - t0
            inter += res.intervened
        print(
            f"rollout step, solver={solver!r} (intervened on {inter / args.steps:.0%}): "
            f"{stats(times[100:])}"
        )

    n = args.batch
    reps = max(50, args.steps // n)
    for backend in ("closed_form", "proxsuite_parallel"):
        batch = BatchSafetyFilter(make_filter(np.random.default_rng(args.seed)), n, backend)
        data = [problems(rng, n, zones) for _ in range(reps)]
        for d in data[:10]:
            batch.filter_arrays(*d)
        bt = np.empty(reps)
        methods: dict[str, int] = {}
        for k, d in enumerate(data):
            t0 = time.perf_counter()
            res = batch.filter_arrays(*d)
            bt[k] = time.perf_counter() - t0
            for m in res.method:
                methods[m] = methods.get(m, 0) + 1
        print(
            f"batched {n:3d} [{backend:18s}]: {stats(bt)}   "
            f"throughput {n / np.median(bt):10,.0f} systems/s   solved by {methods}"
        )
    if args.deployed_envs > 0:
        deployed(args.deployed_envs, args.deployed_blocks, args.deployed_block_steps, args.seed,
                 args.deployed_clock)


if __name__ == "__main__":
    main()
