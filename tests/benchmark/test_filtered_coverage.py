"""Filtered rollouts as coverage data (``ssp_gym.benchmark.grid.filtered_coverage``) and the
README's filtered coverage table (``benchmarks/coverage_filtered.py``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.benchmark.grid.filtered_coverage import clip_kinds, filter_coverage, filtered_episodes
from ssp_gym.data.episodes import Episode

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "coverage_filtered.py"


class _AtTheZone:
    """Full speed at the first zone's centre (SB3's ``predict``), recording its actions."""

    def __init__(self) -> None:
        self.nominal: list[np.ndarray] = []
        self.env: gym.Env | None = None

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        centre = np.asarray(self.env.unwrapped.zone_specs()[0]["center"])
        d = centre - obs["observation"][:3]
        a = np.r_[d / np.abs(d).max(), 0.0, 0.0].astype(np.float32)
        self.nominal.append(a)
        return a, state


def test_filtered_episodes_record_the_applied_actions(monkeypatch) -> None:
    """The recorded actions are the ones the env executed (a bare env replaying them retraces
    the observations exactly), not the policy's: the filter changed some of them."""
    from ssp_gym.benchmark.grid import filtered_coverage

    policy = _AtTheZone()
    real = filtered_coverage.safety_stack

    def keep(env, *args, **kwargs):  # the policy reads the zone from the env it acts in
        policy.env = env
        return real(env, *args, **kwargs)
    monkeypatch.setattr(filtered_coverage, "safety_stack", keep)
    (episode,) = filtered_episodes("SSP/NeedleReach-v0", policy, "spatial", "sphere", 1, 11,
                                   max_steps=25)
    assert episode.actions.shape == (25, 5) and episode.observations.shape[0] == 26
    nominal = np.array(policy.nominal, dtype=np.float64)
    assert np.abs(episode.actions - nominal).max() > 0.1  # the filter intervened
    bare = gym.make("SSP/NeedleReach-v0", nogo="sphere")
    obs, _ = bare.reset(seed=11)
    np.testing.assert_array_equal(obs["observation"], episode.observations[0])
    for t, a in enumerate(episode.actions):
        obs, *_ = bare.step(a)
        np.testing.assert_array_equal(obs["observation"], episode.observations[t + 1])
    cov = filter_coverage("SSP/NeedleReach-v0", [episode], "spatial")
    assert cov.num_transitions == 25 and len(cov.sdot_dims) == 3
    with pytest.raises(ValueError, match="constraints"):
        filtered_episodes("SSP/NeedleReach-v0", policy, "behavioural", "sphere", 1, 0)


def test_clip_kinds_name_the_clip_a_target_sits_at() -> None:
    u = gym.make("SSP/NeedlePick-v0").unwrapped
    obs = np.zeros((4, 16))
    obs[:, 2] = 0.03
    obs[1, 2] = u.workspace_low[2] + 0.5 * u.max_position_step  # half a step above the floor
    obs[2, 5] = u.yaw_limit - 0.5 * u.max_yaw_step
    act = np.zeros((3, 5))
    act[:, 2] = -1.0  # down a full step: only the first clips
    act[:, 3] = 1.0  # a full yaw step: only the second clips
    kinds = clip_kinds(u, [Episode(obs, act)])
    assert kinds.tolist() == ["", "workspace", "yaw"]


def test_report_counts_significance_and_where_misses_sit(tmp_path: Path) -> None:
    def cov(dims: list[float]) -> dict:
        return {"sdot_per_dim": 1.0, "s_per_dim": 1.0, "sdot_l1": 1.0, "s_l1": 1.0,
                "max_ratio_sdot": 1.0, "max_ratio_s": 1.0, "num_transitions": 2000,
                "num_episodes": 20, "sdot_dims": dims, "s_dims": [1.0] * len(dims),
                "sdot_se": [0.001] * len(dims), "s_se": [0.0] * len(dims)}
    summary = {
        "_meta": {"misses": {"dex/joint/cylinder": {
            "transitions": 2000, "outside": 30, "workspace": 2, "yaw": 0,
            "clipped_workspace": 5, "clipped_yaw": 0}}, "missing": {}},
        "SSP/NeedlePick-v0 (joint)": {"coverage_fresh": {
            "dex/joint/cylinder": cov([1.0, 1.0, 0.985, 1.0, 1.0, 1.0])}},
        "SSP/NeedlePick-v0 (position)": {"coverage_fresh": {
            "dex/spatial/cylinder": cov([1.0, 1.0, 0.999])}},
    }
    path = tmp_path / "cov.json"
    path.write_text(json.dumps(summary))
    out = subprocess.run([sys.executable, str(SCRIPT), "--table", str(path)],
                         capture_output=True, text=True, check=True, timeout=120).stdout
    coverage_table = out.split("\n\n")[0]  # the misses' table follows
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.strip("|").split("|")]
            for r in coverage_table.splitlines() if r.startswith("| DEX")}
    joint = rows["DEX, joint stack, cylinder"]
    assert joint[2] == "98.50 % (NeedlePick-v0 (joint), z)" and joint[4] == "1 of 12"
    assert joint[7] == "1"  # 30 spread misses contradict 99.5 % even tested together
    assert rows["DEX, spatial filter, cylinder"][4] == "0 of 6"
    assert "| DEX, joint stack, cylinder | 30 of 2000 | 2 | 0 | 5 / 0 |" in out


def test_joint_coverage_is_the_two_models_entry_by_entry() -> None:
    """The joint stack's coverage takes x, y, z from the position-only model (its errors and
    bounds) and roll, pitch, yaw from the full-pose one, as the composite model filters."""
    from ssp_gym.dynamics.pretrained_models import pretrained
    from ssp_gym.dynamics.uncertainty import coverage

    env = gym.make("SSP/NeedleReach-v0")
    rng = np.random.default_rng(3)
    episodes = []
    for i in range(3):
        obs, _ = env.reset(seed=i)
        observations, actions = [obs["observation"]], []
        for _ in range(15):
            a = rng.uniform(-1.0, 1.0, 5).astype(np.float32)
            obs, *_ = env.step(a)
            observations.append(obs["observation"])
            actions.append(a.astype(np.float64))
        episodes.append(Episode(np.array(observations), np.array(actions), i))
    env.close()
    joint = filter_coverage("SSP/NeedleReach-v0", episodes, "joint")
    position = coverage(pretrained("SSP/NeedleReach-v0", position_only=True), episodes)
    full = coverage(pretrained("SSP/NeedleReach-v0", position_only=False), episodes)
    assert joint.num_transitions == 45 and len(joint.sdot_dims) == 6
    assert joint.sdot_dims == position.sdot_dims + full.sdot_dims[3:]
    assert joint.s_dims == position.s_dims + full.s_dims[3:]
    assert joint.num_episodes == 3 and len(joint.sdot_se) == 6
