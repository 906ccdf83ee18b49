"""Recovery demonstrations: expert labels at perturbed, filtered states (DART/DAgger style)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.policies.demos import RECOVERY_SEED, recovery_demonstrations


@pytest.fixture(scope="module")
def pick_recovery():
    return recovery_demonstrations("SSP/NeedlePick-v0", 2, seed=3)


def test_labels_are_the_experts_action_at_the_reached_state(pick_recovery) -> None:
    import gymnasium as gym

    env = gym.make("SSP/NeedlePick-v0", nogo="cylinder")
    env.reset(seed=RECOVERY_SEED)
    oracle = env.unwrapped.oracle_action
    ep = pick_recovery.episodes[0]
    assert ep.actions.shape[0] + 1 == ep.obs["observation"].shape[0]
    for t in (0, 10, 40, ep.actions.shape[0] - 1):
        obs = {k: ep.obs[k][t] for k in ep.obs}
        np.testing.assert_allclose(ep.actions[t], np.clip(oracle(obs), -1, 1))
    env.close()


def test_the_perturbation_moves_the_tool_off_the_experts_route(pick_recovery) -> None:
    from ssp_gym.policies.evaluation import make_env

    env = make_env("SSP/NeedlePick-v0", "cylinder", True)  # episode 0's zone, unperturbed
    obs, _ = env.reset(seed=RECOVERY_SEED)
    tips = [obs["observation"][:3]]
    for _ in range(pick_recovery.episodes[0].actions.shape[0]):
        obs, *_ = env.step(np.clip(env.unwrapped.oracle_action(obs), -1, 1))
        tips.append(obs["observation"][:3])
    env.close()
    perturbed = pick_recovery.episodes[0].obs["observation"][:, :3]
    gap = np.linalg.norm(perturbed - np.asarray(tips), axis=1)
    assert gap[0] == 0.0  # same reset
    assert gap.max() > 3e-3  # millimetres off the expert's own filtered route


def test_deterministic_given_the_seed(pick_recovery) -> None:
    again = recovery_demonstrations("SSP/NeedlePick-v0", 1, seed=3)
    np.testing.assert_array_equal(again.episodes[0].actions, pick_recovery.episodes[0].actions)
    other = recovery_demonstrations("SSP/NeedlePick-v0", 1, seed=4)
    assert not np.array_equal(other.episodes[0].actions, pick_recovery.episodes[0].actions)


@pytest.mark.parametrize("kwargs, match", [
    ({"num_episodes": 0}, "num_episodes"),
    ({"noise": -1.0}, "noise"),
    ({"noise": float("nan")}, "noise"),
    ({"correlation": 1.0}, "correlation"),
    ({"zones": ()}, "zone shape"),
    ({"zones": ("cube",)}, "unknown zone shapes"),
])
def test_bad_arguments(kwargs, match) -> None:
    args = {"num_episodes": 1, **kwargs}
    with pytest.raises(ValueError, match=match):
        recovery_demonstrations("SSP/NeedleReach-v0", **args)


def test_train_policy_adds_them_and_records_it(tmp_path: Path, demo_root: Path,
                                              reach_demos) -> None:
    from ssp_gym.policies.train_options import train_command

    del reach_demos  # the 10-episode dataset must exist before a 3-demo training reads it
    from ssp_gym.policies.training import train_policy

    with pytest.raises(ValueError, match="imitation learners"):
        train_policy("dex", "SSP/NeedleReach-v0", recovery_demos=2, out=tmp_path / "x")
    with pytest.raises(ValueError, match="recovery_demos"):
        train_policy("bc", "SSP/NeedleReach-v0", recovery_demos=-1, out=tmp_path / "x")
    res = train_policy("bc", "SSP/NeedleReach-v0", steps=20, demos=3, recovery_demos=2,
                       out=tmp_path / "bc", eval_every=0, final_episodes=0,
                       demo_root=demo_root, progress=False)
    summary = json.loads((res.out / "summary.json").read_text())
    assert summary["recovery_demos"] == 2
    assert "--recovery-demos 2" in train_command(summary)
