"""Coverage of the safety filter's observer under measurement noise: the scripted expert under
``SafetyFilterWrapper`` (``obs_noise`` as given, default: estimated) with uniform noise of
``--noise`` metres on the tool position, 4 tasks x 2 shapes x ``--seeds`` seeds. On every step
the observer runs, the noise-free tool position is compared with its estimate: the share of
(step, axis) pairs inside ``observer_e_s`` (stated level: ``OBSERVER_LEVEL`` per axis), the mean
``e_s`` and the noise level it estimated.

Run: ``nice -n 5 python benchmarks/observer_coverage.py --seeds 3``
"""

from __future__ import annotations

import argparse
import warnings

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.benchmark.stress.faults import ObservationNoiseWrapper
from ssp_gym.benchmark.stress.usefulness import USEFULNESS_TASKS
from ssp_gym.wrappers import SafetyFilterWrapper
from ssp_gym.wrappers.observer import OBSERVER_LEVEL


class _Truth(gym.Wrapper):
    """Keeps the noise-free tool position after each step."""

    def step(self, action):
        out = self.env.step(action)
        self.position = out[0]["observation"][:3].copy()
        return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--noise", type=float, default=0.001, help="half-width, metres")
    p.add_argument("--obs-noise", type=float, default=None, help="declared std, metres")
    args = p.parse_args()
    inside = np.zeros(3)
    steps = 0
    radii, levels = [], []
    collided = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for task in USEFULNESS_TASKS:
            for shape in ("sphere", "cylinder"):
                truth = _Truth(gym.make(task, nogo=shape))
                env = SafetyFilterWrapper(ObservationNoiseWrapper(truth, args.noise, seed=0),
                                          obs_noise=args.obs_noise)
                for seed in range(args.seeds):
                    obs, _ = env.reset(seed=seed)
                    hit = False
                    for _ in range(100):
                        obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
                        hit |= bool(info["collision"])
                        ident = info["safety"]["identification"]
                        if ident["observer"]:
                            err = np.abs(ident["observer_estimate"] - truth.position)
                            inside += err <= ident["observer_e_s"]
                            steps += 1
                            radii.append(ident["observer_e_s"])
                            levels.append(ident["noise_std"])
                    collided += int(hit)
                env.close()
    print(f"noise +-{args.noise * 1e3:g} mm uniform (std {args.noise / np.sqrt(3) * 1e3:.3f} mm), "
          f"obs_noise={args.obs_noise}: {steps} observed steps, {collided} colliding episodes")
    mean_es = np.round(np.mean(radii, axis=0) * 1e3, 3).tolist()
    print(f"coverage per axis {np.round(inside / max(steps, 1), 4).tolist()} "
          f"(stated {OBSERVER_LEVEL}); mean e_s {mean_es} mm; estimated noise std "
          f"{np.round(np.mean(levels, axis=0) * 1e3, 3).tolist()} mm")


if __name__ == "__main__":
    main()
