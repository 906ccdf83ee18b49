"""The CLF follower on the two-arm tasks: it executes the per-arm plan with its handover (one
CLF-QP per arm on a single-arm model placed at that arm) and never asks the scripted expert."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.dynamics import pretrained
from ssp_gym.envs.bimanual import BimanualPSMEnv
from ssp_gym.envs.psm_env import RCM
from ssp_gym.policies import CLFPolicy, load_policy
from ssp_gym.policies.multi_arm_clf import ARM_MODEL_ENV_ID, arm_models

TASKS = ("NeedleRegrasp", "BiPegTransfer")


@pytest.fixture
def no_oracle(monkeypatch: pytest.MonkeyPatch) -> None:
    """The two-arm experts raise: a policy that calls them fails."""

    def refuse(self: BimanualPSMEnv, obs: dict) -> np.ndarray:
        raise AssertionError("the CLF follower called oracle_action")

    for task in TASKS:
        monkeypatch.setattr(type(gym.make(f"SSP/{task}-v0").unwrapped), "oracle_action", refuse)


def _episode(env: gym.Env, pol: CLFPolicy, seed: int) -> dict:
    obs, _ = env.reset(seed=seed)
    log: dict = {"success_at": None, "jaw": [], "held": [], "clash": False}
    held_before = np.asarray(obs["observation"][24:26] > 0.5)
    for t in range(100):
        action, _ = pol.predict(obs, episode_start=np.array([t == 0]))
        assert action.shape == (10,)
        log["jaw"].append((float(action[4]), float(action[9])))
        log["held"].append(held_before)
        obs, _, terminated, truncated, info = env.step(action)
        held_before = np.asarray(info["grasped"], dtype=bool)
        log["clash"] |= bool(info["clash"])
        if info["is_success"] and log["success_at"] is None:
            log["success_at"] = t
        if terminated or truncated:
            break
    log["jaw"], log["held"] = np.array(log["jaw"]), np.array(log["held"])
    return log


@pytest.mark.parametrize("task", TASKS)
def test_clf_hands_over_without_the_oracle(task: str, no_oracle: None) -> None:
    env = gym.make(f"SSP/{task}-v0")
    pol = CLFPolicy(env)
    for seed in (0, 1):
        log = _episode(env, pol, seed)
        assert log["success_at"] is not None, (task, seed)
        assert not log["clash"]
        jaw1, held = log["jaw"][:, 0], log["held"]
        # psm1 opens its jaws on the object only at a step that starts with psm2 holding it
        opens = [t for t in range(1, len(jaw1)) if jaw1[t] > 0 and held[t, 0]]
        assert opens and all(held[t, 1] for t in opens), (task, seed)
        both = np.flatnonzero(held.all(axis=1))
        assert both.size > 0  # a real handover: both hold at once
        if task == "NeedleRegrasp":  # the needle is never dropped on the way
            assert held[: log["success_at"] + 1].any(axis=1).all()
        else:  # psm1 picks first, psm2 takes over at the handover, then lets go on the peg
            first1, first2 = int(np.argmax(held[:, 0])), int(np.argmax(held[:, 1]))
            assert 0 < first1 < first2 <= both[0]
            assert not held[-1].any()
    env.close()


def test_arm_models_are_the_single_arm_model_at_each_arm() -> None:
    env = gym.make("SSP/NeedleRegrasp-v0")
    env.reset(seed=0)
    single = pretrained(ARM_MODEL_ENV_ID, position_only=True).numpy()
    models = arm_models(env.unwrapped)
    assert len(models) == 2
    x = np.array([0.01, -0.02, 0.04])
    for arm, model in enumerate(models):
        shift = env.unwrapped.instrument_geometry(arm)["rcm"] - RCM
        np.testing.assert_allclose(model.offset, shift)
        for got, want in zip(model.fg(x), single.fg(x - shift), strict=True):
            np.testing.assert_array_equal(got, want)
    assert abs(models[0].offset[1] - models[1].offset[1]) == pytest.approx(0.1)  # 10 cm apart
    env.close()


def test_arm_models_refuse_another_plant() -> None:
    env = gym.make("SSP/NeedleRegrasp-v0", control_dt=0.05)
    with pytest.raises(ValueError, match="another plant.*control_dt"):
        CLFPolicy(env)
    env.close()


def test_clf_file_on_two_arms_acts_the_same(tmp_path, no_oracle: None) -> None:
    env = gym.make("SSP/BiPegTransfer-v0")
    pol = CLFPolicy(env, beta=12.0)
    path = pol.save(tmp_path / "clf.pt")
    loaded = load_policy(path).bind(env)
    obs, _ = env.reset(seed=3)
    for t in range(15):
        start = np.array([t == 0])
        a, _ = pol.predict(obs, episode_start=start)
        b, _ = loaded.predict(obs, episode_start=start)
        np.testing.assert_array_equal(a, b)
        obs, *_ = env.step(a)
    env.close()
