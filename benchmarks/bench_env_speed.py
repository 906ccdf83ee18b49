"""Environment speed: control steps per second per task, scripted expert, no rendering.

Usage::

    python benchmarks/bench_env_speed.py [--steps 2000] [--repeats 3] [--nogo none|sphere|cylinder]
                                         [--tasks NeedleReach PegTransfer ...] [--compare REV]
                                         [--clock wall|cpu]

Each case runs ``--steps`` control steps of the scripted expert in one process on one core
(PyBullet DIRECT is single-threaded), resetting episodes as they end. The time spent in
``step`` and in ``reset`` is accumulated separately, so every case reports steps/s **without
resets** (step time only) and **with resets** (step and reset time); each over ``--repeats``
repeats, as the best (``max``, from the shortest time) and the median. ``--clock cpu`` times
with the process's CPU time instead of the wall clock: on cores shared with other jobs the
wall clock also counts the time the process waited for a core, the CPU time does not.

``--compare REV`` measures the same cases with the code of git revision ``REV`` (exported with
``git archive`` into a temporary directory) and with the working tree, alternating old and new
in fresh processes repeat by repeat, and prints both side by side with the ratio new/old of
the medians: a speed claim is that ratio, not an absolute time on shared cores. Targets
(issue 2): at least 500 steps/s for NeedleReach and PathFollow, at least 200 for PegTransfer.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGETS = {"SSP/NeedleReach-v0": 500.0, "SSP/PathFollow-v0": 500.0, "SSP/PegTransfer-v0": 200.0}
REPO = Path(__file__).resolve().parents[1]


def time_case(env_id: str, steps: int, nogo: str | None, clock: str = "wall",
              **kwargs: Any) -> tuple[float, float]:
    """Seconds spent in ``step`` and in ``reset`` over ``steps`` expert control steps
    (``clock``: ``"wall"`` or ``"cpu"``, this process's CPU time)."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401  (registers the ids)

    env = gym.make(env_id, nogo=nogo, **kwargs)
    now = time.perf_counter if clock == "wall" else time.process_time
    try:
        obs, _ = env.reset(seed=0)
        expert = env.unwrapped.oracle_action
        episode = 0
        t_step = t_reset = 0.0
        for _ in range(steps):
            action = expert(obs)
            t0 = now()
            obs, _, terminated, truncated, _ = env.step(action)
            t_step += now() - t0
            if terminated or truncated:
                episode += 1
                t0 = now()
                obs, _ = env.reset(seed=episode)
                t_reset += now() - t0
        return t_step, t_reset
    finally:
        env.close()


def cases(tasks: list[str] | None) -> list[tuple[str, str, dict[str, Any]]]:
    """``(env id, label, make kwargs)`` of every benchmarked case (PathFollow per path)."""
    from ssp_gym.envs.registration import ENV_IDS

    out: list[tuple[str, str, dict[str, Any]]] = []
    for env_id in ENV_IDS:
        if tasks and not any(t.lower() in env_id.lower() for t in tasks):
            continue
        if env_id == "SSP/PathFollow-v0":
            for path in ("straight", "circular", "triangular"):
                out.append((env_id, f"{env_id} ({path})", {"path": path}))
        else:
            out.append((env_id, env_id, {}))
    if not out:
        raise ValueError(f"--tasks {tasks} matches no env id")
    return out


def measure_once(steps: int, nogo: str | None, tasks: list[str] | None,
                 clock: str = "wall") -> dict[str, list[float]]:
    """``{label: [step seconds, reset seconds]}`` of one repeat over every case."""
    return {label: list(time_case(env_id, steps, nogo, clock, **kw))
            for env_id, label, kw in cases(tasks)}


def _worker(args: argparse.Namespace) -> None:
    print(json.dumps(measure_once(args.steps, _nogo(args.nogo), args.tasks, args.clock)))


def _nogo(text: str) -> str | None:
    return None if text == "none" else text


def _rates(steps: int, runs: list[list[float]]) -> dict[str, float]:
    no_reset = [steps / t for t, _ in runs]
    with_reset = [steps / (t + r) for t, r in runs]
    return {"no_reset_best": max(no_reset), "no_reset_median": statistics.median(no_reset),
            "reset_best": max(with_reset), "reset_median": statistics.median(with_reset)}


def _run_side(code_root: Path, args: argparse.Namespace) -> dict[str, list[float]]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--steps",
           str(args.steps), "--nogo", args.nogo, "--clock", args.clock]
    if args.tasks:
        cmd += ["--tasks", *args.tasks]
    env = {**os.environ, "PYTHONPATH": str(code_root), "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _export(rev: str, dest: Path) -> None:
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "ssp_gym"],
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="control steps per case")
    parser.add_argument("--repeats", type=int, default=3, help="repeats (min/median over them)")
    parser.add_argument("--nogo", default="none", choices=["none", "sphere", "cylinder"])
    parser.add_argument("--tasks", nargs="*", default=None,
                        help="substrings of the env ids to run (default: all)")
    parser.add_argument("--compare", metavar="REV", default=None,
                        help="also measure git revision REV, alternating, and print the ratios")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="time with the wall clock or with the process's CPU time")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.steps < 1 or args.repeats < 1:
        raise SystemExit("--steps and --repeats must be >= 1")
    if args.worker:
        _worker(args)
        return
    nogo = _nogo(args.nogo)
    head = (f"(nogo={nogo}, {args.steps} steps x {args.repeats} repeats, {args.clock} clock; "
            "steps/s best/median, without | with resets)")
    if args.compare is None:
        runs: dict[str, list[list[float]]] = {}
        for _ in range(args.repeats):
            for label, tr in measure_once(args.steps, nogo, args.tasks, args.clock).items():
                runs.setdefault(label, []).append(tr)
        print(f"{'task':34s} {'no resets':>15s} {'with resets':>15s} {'target':>7s}  {head}")
        for env_id, label, _ in cases(args.tasks):
            r = _rates(args.steps, runs[label])
            target = TARGETS.get(env_id)
            mark = "" if target is None else (" ok" if r["reset_median"] >= target else " BELOW")
            tgt = "-" if target is None else f"{target:.0f}"
            print(f"{label:34s} {r['no_reset_best']:7.0f}/{r['no_reset_median']:<7.0f} "
                  f"{r['reset_best']:7.0f}/{r['reset_median']:<7.0f} {tgt:>7s}{mark}")
        return
    rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.compare],
                         capture_output=True, text=True, check=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="bench-env-") as tmp:
        _export(rev, Path(tmp))
        sides: dict[str, dict[str, list[list[float]]]] = {"old": {}, "new": {}}
        for _ in range(args.repeats):
            for side, root in (("old", Path(tmp)), ("new", REPO)):
                for label, tr in _run_side(root, args).items():
                    sides[side].setdefault(label, []).append(tr)
    print(f"old = {rev}, new = working tree {head}")
    print("steps/s old -> new, best/median over the repeats; ratio new/old of the best and of "
          "the medians")
    print(f"{'task':34s} {'without resets':>34s}   {'with resets':>34s}")
    for _, label, _ in cases(args.tasks):
        if label not in sides["old"]:  # an env the old revision does not have
            print(f"{label:34s} (not in {rev})")
            continue
        o = _rates(args.steps, sides["old"][label])
        n = _rates(args.steps, sides["new"][label])
        cols = []
        for kind in ("no_reset", "reset"):
            ob, om, nb, nm = (o[f"{kind}_best"], o[f"{kind}_median"], n[f"{kind}_best"],
                              n[f"{kind}_median"])
            cols.append(f"{ob:5.0f}/{om:<5.0f} -> {nb:5.0f}/{nm:<5.0f} "
                        f"x{nb / ob:4.2f}/{nm / om:<4.2f}")
        print(f"{label:34s} {cols[0]:>34s}   {cols[1]:>34s}")


if __name__ == "__main__":
    main()
