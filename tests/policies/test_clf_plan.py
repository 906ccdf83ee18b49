"""The CLF follower executes the task's reference plan and never asks the scripted expert."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.envs.psm_env import PSMEnv
from ssp_gym.policies import CLFPolicy


@pytest.fixture
def no_oracle(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every env's scripted expert raises: a policy that calls it fails."""

    def refuse(self: PSMEnv, obs: dict) -> np.ndarray:
        raise AssertionError("the CLF follower called oracle_action")

    for cls in {type(gym.make(f"SSP/{t}-v0").unwrapped) for t in
                ("NeedleReach", "NeedlePick", "GauzeRetrieve", "PegTransfer", "PathFollow")}:
        monkeypatch.setattr(cls, "oracle_action", refuse)


def _episode(env: gym.Env, pol: CLFPolicy, seed: int, steps: int = 100) -> dict:
    """One episode; the step of the first success and, per step, jaw command, yaw and yaw
    target and the grasped flag."""
    obs, _ = env.reset(seed=seed)
    log: dict = {"success_at": None, "jaw": [], "yaw_error": [], "grasped": []}
    for t in range(steps):
        action, _ = pol.predict(obs, episode_start=np.array([t == 0]))
        plan = pol.plan
        obs, _, terminated, truncated, info = env.step(action)
        log["jaw"].append(float(action[4]))
        log["yaw_error"].append(float(plan.yaw[0] - obs["observation"][5]))
        log["grasped"].append(bool(info.get("grasped", False)))
        if info["is_success"] and log["success_at"] is None:
            log["success_at"] = t
        if terminated or truncated:
            break
    return log


@pytest.mark.parametrize("task", ["NeedleReach", "NeedlePick"])
def test_clf_succeeds_without_the_oracle(task: str, no_oracle: None) -> None:
    env = gym.make(f"SSP/{task}-v0")
    pol = CLFPolicy(env)
    for seed in (0, 1, 2):
        log = _episode(env, pol, seed)
        assert log["success_at"] is not None, (task, seed)
        if task == "NeedlePick":
            jaw = np.array(log["jaw"])
            closed = int(np.argmax(jaw < 0))
            assert jaw[0] == 1.0 and jaw[closed] == -1.0 and np.all(jaw[closed:] == -1.0)
            # the jaws close across the needle: the yaw is on target by then
            assert abs(log["yaw_error"][closed]) < 0.06
            assert log["grasped"][closed] and not any(log["grasped"][:closed])
    env.close()


def test_clf_transfers_the_peg_and_lets_go(no_oracle: None) -> None:
    env = gym.make("SSP/PegTransfer-v0")
    pol = CLFPolicy(env)
    log = _episode(env, pol, 0)
    env.close()
    assert log["success_at"] is not None
    jaw = np.array(log["jaw"])
    changes = [int(i) + 1 for i in np.flatnonzero(np.diff(jaw))]
    assert jaw[0] == 1.0 and len(changes) == 2  # open, close at the block, open at release
    assert jaw[changes[0]] == -1.0 and jaw[changes[1]] == 1.0
    grasped = np.array(log["grasped"])
    assert grasped[changes[0]:changes[1]].all() and not grasped[changes[1]:].any()


def test_clf_follows_a_changed_plan(no_oracle: None) -> None:
    """A new episode (a new plan) restarts the follower on it, even without episode_start."""
    env = gym.make("SSP/NeedlePick-v0")
    pol = CLFPolicy(env)
    obs, _ = env.reset(seed=0)
    pol.predict(obs)
    first = pol.plan
    obs, _ = env.reset(seed=1)
    pol.predict(obs)
    assert not pol.plan.same_route(first)
    np.testing.assert_allclose(pol.plan.waypoints[0], obs["observation"][:3], atol=1e-6)
    env.close()
