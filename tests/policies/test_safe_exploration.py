"""Safe exploration: training-time collisions counted for every RL training, under the filter
none; PPO-Lagrangian's cost penalty and multiplier."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from ssp_gym.policies import train_policy
from ssp_gym.policies.collisions import CollisionTally
from ssp_gym.policies.ppo import LagrangianCostPenalty


def test_collision_tally_counts_steps_and_episodes() -> None:
    tally = CollisionTally(2)
    hit, clear = {"collision": True}, {"collision": False}
    tally.update([hit, clear], [False, False])
    tally.update([hit, hit], [True, False])  # env 0's episode ends having collided twice
    tally.update([clear, clear], [False, True])  # env 1's ends having collided once
    tally.update([hit, clear], [False, False])  # env 0's new episode collides, still running
    assert tally.as_dict() == {"collision_steps": 4, "collision_episodes": 2}
    assert tally.as_dict(final=True) == {"collision_steps": 4, "collision_episodes": 3}
    again = CollisionTally(2, tally.as_dict())  # as a resumed training starts
    assert (again.steps, again.episodes) == (4, 2)


class _Costly(gym.Env):
    """Reward 1 per step, cost 1 on every other step, episodes of 4 steps."""

    observation_space = gym.spaces.Box(-1, 1, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        return (np.zeros(1, dtype=np.float32), 1.0, self.t == 4, False,
                {"cost": float(self.t % 2 == 0)})


def test_lagrangian_penalty_shapes_rewards_and_records_episode_costs() -> None:
    env = LagrangianCostPenalty(DummyVecEnv([_Costly, _Costly]), multiplier=0.5)
    env.reset()
    rewards = [env.step(np.zeros((2, 1)))[1] for _ in range(4)]
    # steps 2 and 4 cost 1: reward 1 - 0.5
    assert np.allclose(rewards, [[1, 1], [0.5, 0.5], [1, 1], [0.5, 0.5]])
    assert env.episode_costs == [2.0, 2.0]


@pytest.mark.slow
def test_training_counts_collisions_and_none_under_the_filter(tmp_path) -> None:
    common = dict(nogo="cylinder", steps=300, demos=3, seed=0, eval_every=0,
                  checkpoint_every=0, final_episodes=0, demo_root=tmp_path / "demos",
                  progress=False, resume_every=0)
    filtered = train_policy("sac", "SSP/NeedleReach-v0", safety=True, out=tmp_path / "safe",
                            **common)
    assert filtered.train_collisions == {"collision_steps": 0, "collision_episodes": 0}
    summary = json.loads((tmp_path / "safe" / "summary.json").read_text())
    assert summary["train_collisions"] == filtered.train_collisions
    # PPO-Lagrangian: the multiplier follows the episode costs (here from 0.5, limit 100:
    # every episode is under the limit, so it falls to 0 at the first update)
    lag = train_policy("ppo", "SSP/NeedleReach-v0", out=tmp_path / "lag",
                       algo_kwargs={"cost_limit": 100.0, "lagrangian_init": 0.5,
                                    "lagrangian_lr": 1.0, "n_steps": 128, "batch_size": 64},
                       **common)
    summary = json.loads((tmp_path / "lag" / "summary.json").read_text())
    assert summary["lagrange_multiplier"] == 0.0
    assert lag.train_collisions is not None and lag.train_collisions["collision_steps"] >= 0
    # offline learners have no training env
    bc = train_policy("bc", "SSP/NeedleReach-v0", out=tmp_path / "bc",
                      **{**common, "steps": 5})
    assert bc.train_collisions is None
    with pytest.raises(ValueError, match="need cost_limit"):
        train_policy("ppo", "SSP/NeedleReach-v0", out=tmp_path / "bad",
                     algo_kwargs={"lagrangian_lr": 1.0}, **common)


def test_cli_refuses_the_lagrangian_options_for_other_algos(tmp_path, capsys) -> None:
    from ssp_gym.cli import main

    assert main(["train", "--algo", "sac", "--env", "SSP/NeedleReach-v0", "--cost-limit", "0",
                 "--steps", "10", "--out", str(tmp_path / "x"), "--no-progress"]) != 0
    assert "only apply to --algo ppo" in capsys.readouterr().err
    assert not (tmp_path / "x" / "policy.pt").exists()
