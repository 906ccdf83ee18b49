"""Each task's behaviour frame (anchor and phase), read from live and recorded observations."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.data import collect_demonstrations, load_episodes
from ssp_gym.safety import BehaviourFrameEnv


def expert_run(env_id: str, seed: int, steps: int = 100) -> list[dict]:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(env.unwrapped.oracle_action(obs))
        out.append(obs)
    env.close()
    return out


def batch(obs_list: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}


@pytest.mark.parametrize("env_id", ["SSP/NeedleReach-v0", "SSP/GauzeRetrieve-v0",
                                    "SSP/NeedlePick-v0", "SSP/PegTransfer-v0",
                                    "SSP/PathFollow-v0"])
def test_frames_of_a_batch_are_the_frames_of_each_observation(env_id):
    env = gym.make(env_id).unwrapped
    assert isinstance(env, BehaviourFrameEnv)
    run = expert_run(env_id, 3, steps=60)
    anchors, phases = env.behaviour_frame(batch(run))
    assert anchors.shape == (len(run), 6) and phases.shape == (len(run),)
    for k in (0, 20, 40, 60):
        a, p = env.behaviour_frame(run[k])
        np.testing.assert_array_equal(a, anchors[k])
        assert int(p) == phases[k] and 0 <= int(p) < len(env.behaviour_phases)


def test_pick_frames_anchor_the_object_then_the_goal():
    env = gym.make("SSP/NeedlePick-v0").unwrapped
    assert env.behaviour_phases == ("grasp", "carry")
    run = expert_run("SSP/NeedlePick-v0", 5)
    anchors, phases = env.behaviour_frame(batch(run))
    assert phases[0] == 0 and phases[-1] == 1 and np.all(np.diff(phases) >= 0)
    first = run[0]["observation"]
    np.testing.assert_allclose(anchors[0, :3], first[7:10])  # the needle lying on the tray
    yaw = (first[13] + math.pi / 2) % math.pi - math.pi / 2
    assert math.isclose(anchors[0, 5], yaw) and np.all(anchors[:, 3:5] == 0)
    held = phases == 1
    np.testing.assert_allclose(anchors[held, :3], batch(run)["desired_goal"][held])
    np.testing.assert_allclose(anchors[held, 5], batch(run)["observation"][held, 5])


def test_peg_transfer_frames_grasp_carry_and_release():
    env = gym.make("SSP/PegTransfer-v0").unwrapped
    run = expert_run("SSP/PegTransfer-v0", 2)
    anchors, phases = env.behaviour_frame(batch(run))
    changes = np.flatnonzero(np.diff(phases))
    assert phases[0] == 0 and len(changes) == 2 and phases[-1] == 0  # grasp, carry, released
    o = batch(run)["observation"]
    np.testing.assert_allclose(anchors[0, :3], o[0, :3] + o[0, 10:13])  # the grasp point
    carry = phases == 1
    np.testing.assert_allclose(anchors[carry, :3], batch(run)["desired_goal"][carry])


def test_recorded_demonstrations_read_the_same_frames(tmp_path):
    ds = collect_demonstrations("SSP/NeedlePick-v0", 2, max_steps=40, root=tmp_path,
                                progress=False)
    env = gym.make("SSP/NeedlePick-v0").unwrapped
    for ep, seed in zip(load_episodes(ds.id, root=tmp_path), (0, 1), strict=True):
        assert ep.desired_goals.shape == (41, 3)
        live = env.behaviour_frame(batch(expert_run("SSP/NeedlePick-v0", seed, steps=40)))
        rec = env.behaviour_frame(ep.goal_observations())
        np.testing.assert_allclose(rec[0], live[0])
        np.testing.assert_array_equal(rec[1], live[1])


def test_bad_observations_raise():
    env = gym.make("SSP/NeedlePick-v0").unwrapped
    with pytest.raises(ValueError, match="goal-dict"):
        env.behaviour_frame(np.zeros(15))
    with pytest.raises(ValueError, match="same leading shape"):
        env.behaviour_frame({"observation": np.zeros((3, 15)), "desired_goal": np.zeros((2, 3))})
