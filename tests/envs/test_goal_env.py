"""The SSP envs are gymnasium-robotics GoalEnvs whose compute_* methods agree with step, pass
Gymnasium's env checker, and refuse bad constructor arguments and complex actions."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium_robotics.core import GoalEnv

import ssp_gym  # noqa: F401  (registers the SSP/ envs)
from ssp_gym.envs.registration import ENV_IDS

BARE_IDS = sorted(ENV_IDS)


@pytest.mark.parametrize("env_id", BARE_IDS)
def test_every_bare_id_is_a_goal_env_and_passes_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    try:
        assert isinstance(env.unwrapped, GoalEnv)
        with warnings.catch_warnings():
            # the checker also makes a render_mode="human" env, which runs headless here
            warnings.filterwarnings("ignore", message=".*needs a display.*")
            check_env(env.unwrapped)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", BARE_IDS)
def test_every_bare_id_passes_sb3_env_checker(env_id: str) -> None:
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # SB3 warns about anything it finds dubious
            sb3_check_env(env.unwrapped)  # also checks compute_reward against step's reward
    finally:
        env.close()


def _rollout(env: gym.Env, steps: int, seed: int = 0) -> list[tuple[Any, ...]]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        a = env.unwrapped.oracle_action(obs) if rng.random() < 0.7 else env.action_space.sample()
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("env_id", ["SSP/NeedleReach-v0", "SSP/PegTransfer-v0"])
def test_compute_methods_agree_with_step_one_by_one_and_batched(env_id: str) -> None:
    env = gym.make(env_id, nogo="sphere", terminate_on_collision=True)
    base = env.unwrapped
    try:
        steps = _rollout(env, 30)
        for obs, reward, terminated, _, info in steps:
            ag, dg = obs["achieved_goal"], obs["desired_goal"]
            assert base.compute_reward(ag, dg, info) == reward
            assert bool(base.compute_terminated(ag, dg, info)) == terminated
            assert not bool(base.compute_truncated(ag, dg, info))
        ag = np.stack([s[0]["achieved_goal"] for s in steps])
        dg = np.stack([s[0]["desired_goal"] for s in steps])
        infos = np.array([s[4] for s in steps], dtype=object)
        np.testing.assert_array_equal(base.compute_reward(ag, dg, infos),
                                      [s[1] for s in steps])
        np.testing.assert_array_equal(base.compute_terminated(ag, dg, infos),
                                      [s[2] for s in steps])
        assert base.compute_truncated(ag, dg, infos).shape == (len(steps),)
    finally:
        env.close()


def test_compute_terminated_follows_collisions_only_when_asked() -> None:
    ag = np.zeros((2, 3, 3))
    collided = np.array([[True, False, True], [False, False, True]])
    infos = np.array([[{"collision": bool(c)} for c in row] for row in collided], dtype=object)
    on = gym.make("SSP/NeedleReach-v0", terminate_on_collision=True)
    off = gym.make("SSP/NeedleReach-v0")
    try:
        np.testing.assert_array_equal(on.unwrapped.compute_terminated(ag, ag, infos), collided)
        # a dict with an array under "collision" (vector-env style) works too
        np.testing.assert_array_equal(
            on.unwrapped.compute_terminated(ag, ag, {"collision": collided}), collided)
        assert not off.unwrapped.compute_terminated(ag, ag, infos).any()
        with pytest.raises(ValueError, match="info dicts"):
            on.unwrapped.compute_terminated(ag, ag, infos[0])
    finally:
        on.close()
        off.close()


def test_her_style_relabelling_reuses_compute_reward() -> None:
    """Success relabelled onto the achieved goal gives reward 0 (what HER relies on)."""
    env = gym.make("SSP/NeedlePick-v0")
    try:
        obs, info = env.reset(seed=3)
        ag = np.repeat(obs["achieved_goal"][None], 4, axis=0)
        r = env.unwrapped.compute_reward(ag, ag, [info] * 4)
        np.testing.assert_array_equal(r, np.zeros(4))
    finally:
        env.close()


@pytest.mark.parametrize("value", ["no", 1, None, 0.0])
def test_terminate_on_collision_must_be_a_bool(value: Any) -> None:
    with pytest.raises(TypeError, match="terminate_on_collision must be a bool"):
        gym.make("SSP/NeedleReach-v0", terminate_on_collision=value)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"render_width": -5}, ValueError, r"render_width must be in \[1, 4096\]"),
        ({"render_height": 0}, ValueError, "render_height must be in"),
        ({"render_width": 100_000}, ValueError, "render_width must be in"),
        ({"render_width": 32.5}, TypeError, "render_width must be an integer"),
        ({"render_height": "240"}, TypeError, "render_height must be an integer"),
        ({"render_width": True}, TypeError, "render_width must be an integer"),
    ],
)
def test_render_size_is_checked_before_pybullet(kwargs: dict[str, Any], error: type,
                                                match: str) -> None:
    with pytest.raises(error, match=match):
        gym.make("SSP/NeedleReach-v0", render_mode="rgb_array", **kwargs)


def test_small_render_size_renders() -> None:
    env = gym.make("SSP/NeedleReach-v0", render_mode="rgb_array", render_width=8,
                   render_height=6)
    try:
        env.reset(seed=0)
        assert env.render().shape == (6, 8, 3)
    finally:
        env.close()


@pytest.mark.parametrize("action", [np.full(5, 0.1 + 0.2j), [0.1j, 0, 0, 0, 0]])
def test_complex_action_is_refused(action: Any) -> None:
    env = gym.make("SSP/NeedleReach-v0")
    try:
        env.reset(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no ComplexWarning: refused before any conversion
            with pytest.raises(ValueError, match="action must be real"):
                env.step(action)
    finally:
        env.close()
