"""Behaviour cloning and the CLF follower reach NeedleReach's goal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ssp_gym.policies import (
    BCConfig,
    BCPolicy,
    CLFPolicy,
    DemoEpisode,
    Demonstrations,
    evaluate_policy,
    load_policy,
    make_env,
    train_bc,
)


def test_bc_high_success_on_needle_reach(reach_demos: Demonstrations) -> None:
    pol, losses = train_bc(reach_demos, BCConfig(epochs=150, batch_size=128))
    assert losses[-1] < losses[0] / 10
    env = make_env("SSP/NeedleReach-v0")
    res = evaluate_policy(pol, env, episodes=10)
    env.close()
    assert res.success >= 0.8, res


def test_clf_follower_on_needle_reach() -> None:
    env = make_env("SSP/NeedleReach-v0")
    res = evaluate_policy(CLFPolicy(env), env, episodes=5)
    env.close()
    assert res.success == 1.0, res
    assert res.collision_rate == 0.0


def _filtered_clf_episode(task: str, zone: str, seed: int, **clf_kwargs) -> tuple[bool, int]:
    """One SSP-CLF episode of the benchmark: (success, steps with a collision at a substep)."""
    import gymnasium as gym
    import numpy as np

    from ssp_gym.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(gym.make(f"SSP/{task}-v0", nogo=zone), gamma=10.0)
    pol = CLFPolicy(env, **clf_kwargs)
    obs, _ = env.reset(seed=seed)
    collisions, success = 0, False
    for t in range(100):
        action, _ = pol.predict(obs, episode_start=np.array([t == 0]))
        obs, _, terminated, truncated, info = env.step(action)
        collisions += bool(info["collision"])
        success = bool(info["is_success"])
        if success or terminated or truncated:
            break
    env.close()
    return success, collisions


def test_clf_saturation_clip_gets_round_the_zone() -> None:
    """Benchmark episode GauzeRetrieve / sphere / reset seed 12014: with the box inside the
    CLF-QP the filtered tool never gets round the sphere; the paper's clipped min-norm action
    gets round and finishes."""
    assert _filtered_clf_episode("GauzeRetrieve", "sphere", 12014, saturation="qp") == (False, 0)
    assert _filtered_clf_episode("GauzeRetrieve", "sphere", 12014) == (True, 0)


def test_clf_via_radius_passes_a_via_point_next_to_the_zone() -> None:
    """Benchmark episode PegTransfer / sphere / reset seed 10010: the point above the goal peg
    is closer to the zone than the safety filter lets the tool come; with a 1 mm threshold the
    follower waits 3 mm from it for the rest of the episode, with ``via_radius`` it goes on."""
    assert _filtered_clf_episode("PegTransfer", "sphere", 10010, via_radius=0.0) == (False, 0)
    assert _filtered_clf_episode("PegTransfer", "sphere", 10010) == (True, 0)


def test_clf_via_patience_passes_a_via_point_the_filter_holds_off() -> None:
    """Benchmark episode PegTransfer / sphere / reset seed 11011: the point above the goal peg
    is so near the sphere that the filtered tool gets no closer than 8.6 mm, beyond the 4 mm
    via radius; after 10 steps without getting closer the follower moves on and finishes."""
    assert _filtered_clf_episode("PegTransfer", "sphere", 11011, via_patience=0) == (False, 0)
    assert _filtered_clf_episode("PegTransfer", "sphere", 11011) == (True, 0)


def test_clf_bad_arguments() -> None:
    import pytest

    with pytest.raises(ValueError, match="via_radius"):
        CLFPolicy(via_radius=-1.0)
    with pytest.raises(ValueError, match="saturation"):
        CLFPolicy(saturation="box")
    for bad in (-1, 2.5, True):  # (a wrong type is a TypeError since the strict checks)
        with pytest.raises((TypeError, ValueError), match="via_patience"):
            CLFPolicy(via_patience=bad)


def test_bc_holds_the_action_entries_constant_in_the_data(tmp_path: Path) -> None:
    """A never-varying demonstrated action entry (a yaw the expert never turns) is emitted at
    its value, not regressed, and the hold survives save/load."""
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(4):
        x = rng.uniform(-0.5, 0.5, (11, 3))
        acts = np.concatenate([np.tanh(x[:-1, :2]), np.full((10, 1), 0.25)], axis=1)
        episodes.append(DemoEpisode({"observation": x, "achieved_goal": x,
                                     "desired_goal": np.zeros((11, 3))}, acts))
    pol, _ = train_bc(Demonstrations(episodes), BCConfig(epochs=2, hidden=(8,)))
    obs = {"observation": rng.uniform(-3, 3, (6, 3)), "desired_goal": np.zeros((6, 3))}
    a = pol.predict(obs)[0]
    np.testing.assert_array_equal(a[:, 2], np.float32(0.25))
    assert np.ptp(a[:, 0]) > 0  # the varying entries are predicted
    loaded = load_policy(pol.save(tmp_path / "bc.pt"), "bc")
    np.testing.assert_array_equal(loaded.predict(obs)[0], a)
    with pytest.raises(ValueError, match="held"):
        BCPolicy(3, 3, np.zeros(6), np.ones(6), 3, (8,), 0, held=[0.0, 2.0, np.nan])
