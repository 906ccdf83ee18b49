"""Seeded filtered rollouts pinned to the actions the filter applied at commit 1a8b28c (before
the per-step hot path was trimmed): a faster step must not change what the filter does.

``data/pinned_rollouts.json`` holds, per rollout, the applied actions, statuses and QP statuses
of 40 steps (the scripted expert on NeedleReach with the default cylinder; full speed at the
centre of GauzeRetrieve's default cylinder; full speed at the seam of two overlapping spheres
on NeedlePick, the second added with ``set_nogo`` after the reset).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.wrappers import SafetyFilterWrapper

PINNED = json.loads((Path(__file__).parent / "data" / "pinned_rollouts.json").read_text())


def _centre_action(centre: np.ndarray, obs: dict) -> np.ndarray:
    d = centre - obs["observation"][:3]
    return np.r_[d / np.abs(d).max(), 0.0, 0.0]


def _action(env: gym.Env, obs: dict, agent: str) -> np.ndarray:
    if agent == "expert":
        return env.unwrapped.oracle_action(obs)
    zones = env.unwrapped.zone_specs()
    centre = np.asarray(zones[0]["center"])
    if agent == "overlap":
        centre = 0.5 * (centre + np.asarray(zones[1]["center"]))
    return _centre_action(centre, obs)


@pytest.mark.slow
@pytest.mark.parametrize("rollout", PINNED["rollouts"], ids=lambda r: f"{r['task']}-{r['agent']}")
def test_filtered_rollout_matches_the_pinned_actions(rollout: dict) -> None:
    env = SafetyFilterWrapper(gym.make(rollout["task"], nogo=rollout["shape"]))
    obs, _ = env.reset(seed=rollout["seed"])
    if rollout["agent"] == "overlap":  # a second sphere 0.8 radii to the side
        z0 = env.unwrapped.zone_specs()[0]
        z1 = dict(z0, center=(np.asarray(z0["center"]) + [0.0, 0.8 * z0["radius"], 0.0]).tolist())
        env.unwrapped.set_nogo([z0, z1])
    actions, status, qp_status = [], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(PINNED["steps"]):
            obs, *_, info = env.step(_action(env, obs, rollout["agent"]))
            actions.append(info["safety"]["action"])
            status.append(info["safety"]["status"])
            qp_status.append(info["safety"]["qp_status"])
    env.close()
    np.testing.assert_allclose(np.array(actions), np.array(rollout["actions"]), rtol=0, atol=1e-12)
    assert status == rollout["status"]
    assert qp_status == rollout["qp_status"]
