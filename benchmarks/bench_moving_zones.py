"""Zones that move under the safety filter: collisions counted at physics substeps, and cost.

Scenarios (NeedleReach, ``SafetyFilterWrapper`` with default options, both zone shapes, reset
seeds ``0 .. --seeds - 1``):

* ``approach S``: a zone starting 6 mm from the still tool (nominal action zero), on the side
  away from the workspace's centre, closing in on the tool's start at ``S`` mm per control step
  with a declared ``"velocity"`` (``ssp_gym.envs.zones.approach_spec``), for ``--approach-steps``
  steps (the tool has room to back away towards the centre);
* ``set_nogo S``: the same zone moved ``S`` mm towards the tool after every step through
  ``set_nogo`` *without* a velocity (the filter's estimator must find it);
* ``breathing``: the default zone on the expert's route breathing +-5 mm vertically with a 3 s
  period; the scripted expert drives, ``--episode-steps`` steps; success counted too.

Each row: collision steps (the env's substep check), episodes with a collision, steps read
``"violated"`` and ``"fallback"``. With ``--baseline`` also the same scenarios with the rows'
time-derivative term zeroed (the rows still follow each zone's position every step: what a
filter that treats zones as still between steps does), to show what the term prevents.
``--overhead`` adds the filter's median per-step overhead (wrapper step minus env step) with the
default zone still and breathing.

Run: ``python benchmarks/bench_moving_zones.py [--seeds 8] [--baseline] [--overhead]
[--scenarios approach] [--speeds 3 4]``
"""

from __future__ import annotations

import argparse
import contextlib
import time
import warnings

import gymnasium as gym
import numpy as np
from bench_wrappers import _StepTimer  # this folder: the same timer as the step-time table

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.envs.psm_env import WORKSPACE_HIGH, WORKSPACE_LOW
from ssp_gym.envs.zones import approach_spec
from ssp_gym.safety import RowMotion
from ssp_gym.wrappers import SafetyFilterWrapper

ENV_ID = "SSP/NeedleReach-v0"
#: Breathing of the ``breathing`` scenario (issue 36: +-5 mm, 3 s).
BREATHING = {"amplitude": [0.0, 0.0, 0.005], "period": 3.0}


def _beside(tip: np.ndarray, shape: str, gap: float) -> tuple[dict, np.ndarray]:
    """A zone ``gap`` metres from the tip, on the side away from the workspace's centre, and
    the unit direction from it to the tool."""
    d = 0.5 * (WORKSPACE_LOW + WORKSPACE_HIGH) - tip
    d /= np.linalg.norm(d)
    if shape == "sphere":
        r = 0.008
        return {"type": "sphere", "center": (tip - d * (r + gap)).tolist(), "radius": r}, d
    axis = np.cross(d, [0.0, 0.0, 1.0])
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-6 else np.array([1.0, 0, 0])
    r = 0.005
    return {"type": "cylinder", "center": (tip - d * (r + gap)).tolist(), "axis": axis.tolist(),
            "radius": r, "length": 0.03}, d


@contextlib.contextmanager
def _motion_hidden(hidden: bool):  # noqa: ANN201 - a context manager
    """The baseline: the rows follow the zones' positions but get no time-derivative term
    (``RowMotion.rates`` zero), as a filter that treats each zone as still between steps."""
    if not hidden:
        yield
        return
    original = RowMotion.rates
    RowMotion.rates = lambda self, s, grad, hess=None, e_s=None: np.zeros(self.rows.size)
    try:
        yield
    finally:
        RowMotion.rates = original


def episode(scenario: str, shape: str, seed: int, speed: float, steps: int,
            baseline: bool) -> dict[str, int]:
    """One episode of ``scenario``; the counts of the module docstring."""
    env = SafetyFilterWrapper(gym.make(ENV_ID, nogo=shape))
    obs, _ = env.reset(seed=seed)
    base = env.unwrapped
    between = None
    act = None
    if scenario == "breathing":
        spec = {k: v for k, v in base.zone_specs()[0].items() if k != "velocity"}
        base.set_nogo([dict(spec, motion=BREATHING)])
        obs, _ = env.reset(seed=seed)
        act = base.oracle_action
    else:
        tip = obs["observation"][:3].copy()
        spec, d = _beside(tip, shape, gap=0.006 if scenario == "approach" else 0.010)
        if scenario == "approach":
            base.set_nogo(approach_spec(spec, tip, speed * 1e-3 / base.control_dt))
        else:
            base.set_nogo(spec)
            centre = np.asarray(spec["center"])

            def between(k: int) -> None:
                spec["center"] = (centre + speed * 1e-3 * (k + 1) * d).tolist()
                base.set_nogo([spec])
    counts = {"collision_steps": 0, "violated": 0, "fallback": 0, "success": 0}
    with warnings.catch_warnings(), _motion_hidden(baseline):
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(steps):
            obs, _, _, _, info = env.step(np.zeros(5) if act is None else act(obs))
            counts["collision_steps"] += int(info["collision"])
            status = info["safety"]["status"]
            counts[status] = counts.get(status, 0) + 1
            if between is not None:
                between(k)
    counts["success"] = int(bool(info["is_success"]))
    env.close()
    return counts


def overhead_us(moving: bool, shape: str, episodes: int) -> float:
    """Median filter overhead per step (us), expert, default zone still or breathing."""
    inner = _StepTimer(gym.make(ENV_ID, nogo=shape))
    env = SafetyFilterWrapper(inner)
    samples = []
    for ep in range(episodes):
        env.reset(seed=ep)
        if moving:
            spec = {k: v for k, v in env.unwrapped.zone_specs()[0].items() if k != "velocity"}
            env.unwrapped.set_nogo([dict(spec, motion=BREATHING)])
        obs, _ = env.reset(seed=ep)
        for _ in range(100):
            a = env.unwrapped.oracle_action(obs)
            t0 = time.perf_counter()
            obs, *_ = env.step(a)
            samples.append(time.perf_counter() - t0 - inner.last)
    env.close()
    return float(np.median(samples) * 1e6)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--approach-steps", type=int, default=12)
    p.add_argument("--episode-steps", type=int, default=100)
    p.add_argument("--speeds", type=float, nargs="+", default=[1.0, 2.0, 2.5],
                   help="mm per control step of the approach scenarios")
    p.add_argument("--scenarios", nargs="*", default=["approach", "set_nogo", "breathing"],
                   choices=["approach", "set_nogo", "breathing"])
    p.add_argument("--baseline", action="store_true")
    p.add_argument("--overhead", action="store_true")
    args = p.parse_args()
    rows = [("approach", s, args.approach_steps) for s in args.speeds]
    rows += [("set_nogo", 2.0, args.approach_steps + 2), ("breathing", 0.0, args.episode_steps)]
    rows = [r for r in rows if r[0] in args.scenarios]
    print(f"{'scenario':<16}{'shape':<10}{'filter':<10}{'episodes':>9}{'coll. steps':>12}"
          f"{'coll. eps':>10}{'violated':>9}{'fallback':>9}{'success':>8}")
    for scenario, speed, steps in rows:
        for shape in ("sphere", "cylinder"):
            for baseline in ([False, True] if args.baseline else [False]):
                eps = [episode(scenario, shape, s, speed, steps, baseline)
                       for s in range(args.seeds)]
                name = scenario + (f" {speed:g}" if scenario != "breathing" else "")
                print(f"{name:<16}{shape:<10}{'still' if baseline else 'moving':<10}"
                      f"{len(eps):>9}{sum(e['collision_steps'] for e in eps):>12}"
                      f"{sum(e['collision_steps'] > 0 for e in eps):>10}"
                      f"{sum(e.get('violated', 0) for e in eps):>9}"
                      f"{sum(e.get('fallback', 0) for e in eps):>9}"
                      f"{sum(e['success'] for e in eps):>8}", flush=True)
    if args.overhead:
        for shape in ("sphere", "cylinder"):
            still, moving = overhead_us(False, shape, 3), overhead_us(True, shape, 3)
            print(f"filter overhead per step, {shape}: still {still:.1f} us, breathing "
                  f"{moving:.1f} us")


if __name__ == "__main__":
    main()
