"""Chunk queues: a departure from the plan drops the queued chunk (and nothing else does), the
threshold sits above the SSP plant's servo lag, settings are checked and kept in policy files."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.policies import load_policy
from ssp_gym.policies.base import write_policy_file
from ssp_gym.policies.chunks import (
    DEPARTURE_HOLD,
    DEPARTURE_THRESHOLD,
    SSP_POSITION_STEP,
    SSP_TRACKING,
    SSP_YAW_STEP,
    ChunkQueue,
    TrackedEntry,
    resolve_tracking,
)
from ssp_gym.policies.diffusion import DiffusionPolicy

STEP = 0.1  # the toy plant: x <- x + STEP * a[:2]
TOY_TRACKING = (TrackedEntry(0, 0, STEP), TrackedEntry(1, 1, STEP))


def test_ssp_steps_are_the_envs_defaults() -> None:
    from ssp_gym.envs.psm_env import PSMEnv

    params = inspect.signature(PSMEnv.__init__).parameters
    assert params["max_position_step"].default == SSP_POSITION_STEP
    assert params["max_yaw_step"].default == SSP_YAW_STEP
    env = gym.make("SSP/NeedleReach-v0")
    cfg = env.unwrapped.plant_config()
    env.close()
    assert cfg["max_position_step"] == SSP_POSITION_STEP
    # the threshold clears the servo lag's largest shortfall from rest, exp(-dt / tau)
    assert DEPARTURE_THRESHOLD > math.exp(-cfg["control_dt"] / cfg["servo_time_constant"])


@pytest.mark.parametrize("task", ["NeedleReach", "NeedlePick", "GauzeRetrieve", "PegTransfer"])
def test_a_plant_that_follows_the_actions_never_departs(task: str) -> None:
    """The scripted expert, bare: every step's departure stays below the threshold (the
    servo's lag), so a policy that is not interfered with keeps its chunks."""
    env = gym.make(f"SSP/{task}-v0")
    queue = ChunkQueue(1, 5, tracking=SSP_TRACKING)
    worst = 0.0
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        for t in range(100):
            action = env.unwrapped.oracle_action(obs)
            if t:
                worst = max(worst, float(queue.departure(obs["observation"][None])[0]))
            queue.act(obs["observation"][None], np.array([t == 0]),
                      lambda which, a=action: np.asarray(a)[None, None])
            obs, *_ = env.step(action)
    env.close()
    assert 0.0 < worst < DEPARTURE_THRESHOLD


class _CountingSampler:
    """Stands in for ``DiffusionPolicy.sample``: chunk ``c`` (from 1) holds ``0.5 c`` in the
    first two action entries at every step (a constant velocity plan)."""

    def __init__(self, pol: DiffusionPolicy) -> None:
        self.pol, self.calls = pol, 0

    def __call__(self, obs_seq: torch.Tensor, generator: object = None) -> torch.Tensor:
        out = torch.zeros(obs_seq.shape[0], self.pol.horizon, self.pol.action_dim)
        for i in range(obs_seq.shape[0]):
            self.calls += 1
            out[i, :, :2] = min(0.5 * self.calls, 1.0)
        return out


def _toy(**kwargs: object) -> DiffusionPolicy:
    args: dict[str, object] = dict(down_dims=(8, 16), n_groups=4, step_embed_dim=8,
                                   inference_steps=2, tracking=TOY_TRACKING, departure_hold=0)
    args.update(kwargs)
    return DiffusionPolicy(2, 2, -np.ones(4), np.ones(4), -np.ones(5), np.ones(5), **args)


def _obs(x: np.ndarray) -> dict[str, np.ndarray]:
    return {"observation": x, "achieved_goal": x, "desired_goal": np.zeros_like(x)}


def test_a_departure_drops_the_queue_and_samples_at_the_state_reached() -> None:
    pol = _toy()
    fake = _CountingSampler(pol)
    pol.sample = fake  # type: ignore[method-assign]
    x = np.zeros(2)
    acts = []
    for t in range(5):  # the plant follows the plan: one chunk
        a, _ = pol.predict(_obs(x), episode_start=np.array([t == 0]))
        acts.append(a[0])
        x = x + STEP * a[:2]
    assert fake.calls == 1 and acts == pytest.approx([0.5] * 5)
    # something held the tool still for a step (a safety layer): a fresh chunk, at once
    a, _ = pol.predict(_obs(x), episode_start=np.array([False]))
    a, _ = pol.predict(_obs(x), episode_start=np.array([False]))
    assert fake.calls == 2 and a[0] == pytest.approx(1.0)
    counts = pol.sampling_counts
    assert counts == {"actions": 7, "chunks": 2, "departures": 1, "gripper_events": 0}
    # a small deviation (below the threshold, in units of a full step) keeps the chunk
    x = x + STEP * a[:2] + 0.5 * DEPARTURE_THRESHOLD * STEP
    pol.predict(_obs(x), episode_start=np.array([False]))
    assert fake.calls == 2
    # without the rule, the chunk runs on whatever the plant did
    pol = _toy(departure_threshold=None)
    fake = _CountingSampler(pol)
    pol.sample = fake  # type: ignore[method-assign]
    for t in range(8):
        pol.predict(_obs(np.zeros(2)), episode_start=np.array([t == 0]))
    assert fake.calls == 1 and pol.sampling_counts["departures"] == 0


def test_after_a_departure_chunks_stay_short_for_the_hold() -> None:
    hold = 6
    pol = _toy(departure_hold=hold)
    fake = _CountingSampler(pol)
    pol.sample = fake  # type: ignore[method-assign]
    x = np.zeros(2)
    sampled_at = []
    for t in range(30):
        before = fake.calls
        a, _ = pol.predict(_obs(x), episode_start=np.array([t == 0]))
        if fake.calls > before:
            sampled_at.append(t)
        x = x + STEP * a[:2] * (0.0 if t == 3 else 1.0)  # held still once, at step 3
    # a full chunk at 0; the departure seen at step 4 drops it; then chunks of
    # SHORT_ACTION_HORIZON (2) while the departure is recent (steps 4..9), then full ones
    assert sampled_at == [0, 4, 6, 8, 10, 18, 26]
    assert pol.sampling_counts["departures"] == 1


def test_departures_per_sub_env_and_wrapped_angles() -> None:
    queue = ChunkQueue(4, 2, tracking=(TrackedEntry(0, 0, 0.5, angle=True),
                                       TrackedEntry(1, 1, 1.0)))
    calls: list[int] = []

    def sample(which: np.ndarray) -> np.ndarray:
        calls.append(int(which.sum()))
        return np.full((int(which.sum()), 4, 2), 0.2)

    obs = np.array([[math.pi - 0.05, 0.0], [0.0, 0.0], [0.0, 0.0]])
    queue.act(obs, np.ones(3, bool), sample)
    # sub-env 0 turned by 0.1 rad across +-pi (as planned), sub-env 1 moved entry 1 back by
    # 0.2 instead of on by 0.2, sub-env 2 as planned
    nxt = np.array([[-math.pi + 0.05, 0.2], [0.1, -0.2], [0.1, 0.2]])
    np.testing.assert_allclose(queue.departure(nxt), [0.0, 0.4, 0.0], atol=1e-12)
    queue.act(nxt, np.zeros(3, bool), sample)
    assert calls == [3, 1] and queue.counts["departures"] == 1
    queue.reset([2])  # a restarted sub-env has no last action to compare with
    assert queue.departure(nxt)[2] == 0.0


def test_settings_are_checked() -> None:
    assert resolve_tracking("ssp", 13, 5) == SSP_TRACKING
    assert resolve_tracking("ssp", 2, 5) == () and resolve_tracking(None, 13, 5) == ()
    assert resolve_tracking([[0, 1, 0.5]], 2, 2) == (TrackedEntry(0, 1, 0.5, False),)
    with pytest.raises(ValueError, match="tracking must be"):
        resolve_tracking("psm", 13, 5)
    with pytest.raises(ValueError, match="tracking obs index"):
        resolve_tracking([(7, 0, 0.1)], 2, 5)
    with pytest.raises(ValueError, match="tracking step"):
        resolve_tracking([(0, 0, 0.0)], 2, 5)
    with pytest.raises(TypeError, match="tracking angle"):
        resolve_tracking([(0, 0, 0.1, "yes")], 2, 5)
    with pytest.raises(ValueError, match="entries are"):
        resolve_tracking([(0,)], 2, 5)
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError, match="departure_threshold"):
            _toy(departure_threshold=bad)
    with pytest.raises(TypeError, match="departure_threshold"):
        _toy(departure_threshold="high")


def test_settings_in_the_file_and_the_default_for_older_files(tmp_path: Path) -> None:
    pol = _toy(departure_threshold=0.4, departure_hold=3)
    loaded = load_policy(pol.save(tmp_path / "a.pt"), "dp")
    assert isinstance(loaded, DiffusionPolicy)
    assert loaded.departure_threshold == 0.4 and loaded.tracking == TOY_TRACKING
    assert loaded.departure_hold == 3
    off = load_policy(_toy(departure_threshold=None).save(tmp_path / "b.pt"), "dp")
    assert off.departure_threshold is None  # type: ignore[attr-defined]
    # a file written before the option holds neither key: the default rule, SSP layout
    ssp_sized = DiffusionPolicy(13, 3, -np.ones(16), np.ones(16), -np.ones(5), np.ones(5),
                                down_dims=(8, 16), n_groups=4, step_embed_dim=8)
    meta = {k: v for k, v in ssp_sized._metadata().items()
            if k not in ("departure_threshold", "tracking")}
    write_policy_file(tmp_path / "old.pt", "dp", meta, ssp_sized._tensors())
    before = load_policy(tmp_path / "old.pt", "dp")
    assert before.departure_threshold == DEPARTURE_THRESHOLD  # type: ignore[attr-defined]
    assert before.tracking == SSP_TRACKING  # type: ignore[attr-defined]
    assert before.departure_hold == DEPARTURE_HOLD  # type: ignore[attr-defined]
