"""Behaviour cloning and the CLF follower reach NeedleReach's goal."""

from __future__ import annotations

from ssp_gym.policies import (
    BCConfig,
    CLFPolicy,
    Demonstrations,
    evaluate_policy,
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
