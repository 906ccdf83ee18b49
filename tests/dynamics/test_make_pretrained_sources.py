"""The learned-policy coverage sources of ``ssp-gym make-pretrained``: where their files are
looked for, and that every rollout episode starts the policy afresh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ssp_gym.artifacts.dynamics import _EpisodicActor, policy_paths
from ssp_gym.data import collect_demonstrations, load_episodes


def test_policy_paths_finds_train_and_shipped_layouts(tmp_path: Path) -> None:
    (tmp_path / "dex-NeedleReach-v0").mkdir()
    (tmp_path / "dex-NeedleReach-v0" / "policy.pt").write_bytes(b"x")
    (tmp_path / "dp-NeedleReach.pt").write_bytes(b"x")
    (tmp_path / "dp-NeedlePick.pt").write_bytes(b"x")
    assert policy_paths(tmp_path, "SSP/NeedleReach-v0") == {
        "dex": tmp_path / "dex-NeedleReach-v0" / "policy.pt",
        "diffusion-policy": tmp_path / "dp-NeedleReach.pt",
    }
    assert policy_paths(tmp_path, "SSP/PegTransfer-v0") == {}
    assert policy_paths(None, "SSP/NeedleReach-v0") == {}


def test_shipped_policies_folder_is_a_source_for_every_task() -> None:
    from ssp_gym.policies.pretrained import pretrained_root

    root = pretrained_root()
    for task in ("NeedleReach", "NeedlePick", "GauzeRetrieve", "PegTransfer"):
        assert set(policy_paths(root, f"SSP/{task}-v0")) == {"dex", "diffusion-policy"}


class _Recorder:
    """A policy with SB3's predict that records the episode-start flags it is given."""

    def __init__(self) -> None:
        self.flags: list[bool] = []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.flags.append(bool(np.asarray(episode_start).item()))
        return np.zeros(5, dtype=np.float32), state


def test_episodic_actor_flags_the_first_step_of_every_collected_episode(tmp_path: Path) -> None:
    rec = _Recorder()
    ds = collect_demonstrations("SSP/NeedleReach-v0", 3, max_steps=4, seed=7,
                                dataset_id="ssp/NeedleReach/actor-test-v0",
                                policy=_EpisodicActor(rec), root=tmp_path, progress=False)
    episodes = load_episodes(ds)
    lengths = [len(e.actions) for e in episodes]
    assert len(episodes) == 3 and sum(lengths) == len(rec.flags)
    expected = [k == 0 for n in lengths for k in range(n)]
    assert rec.flags == expected


def test_recalibration_takes_the_learned_policies_as_calibration_sources(tmp_path: Path) -> None:
    """With ``policies_dir`` the DEX and diffusion-policy rollouts are calibration groups too:
    the bounds are the maxima over more groups, so never below those of the behaviours alone."""
    import json
    import shutil

    from ssp_gym.artifacts.dynamics import make_pretrained
    from ssp_gym.dynamics.pretrained_models import pretrained_path
    from ssp_gym.policies.pretrained import pretrained_root

    env_id = "SSP/NeedleReach-v0"
    bounds = {}
    for name, policies in (("alone", None), ("learned", pretrained_root())):
        out = tmp_path / name
        out.mkdir()
        for position_only in (False, True):
            shutil.copy(pretrained_path(env_id, position_only), out)
        make_pretrained([env_id], out, steps=10, calibration_episodes=3, fresh_episodes=1,
                        policy_calibration_episodes=3, policy_fresh_episodes=1,
                        filtered_calibration_episodes=0,
                        level=0.9, confidence=None, recalibrate=True, policies_dir=policies,
                        progress=False, log=lambda _: None)
        entry = json.loads((out / "summary.json").read_text())[env_id]
        bounds[name] = entry["bounds"]
        assert set(entry["coverage_fresh"]) >= {"expert", "random", "adversary"}
        sources = ["expert", "noisy-expert", "random"]
        if policies is not None:
            assert {"dex", "diffusion-policy"} <= set(entry["coverage_fresh"])
            sources += ["dex", "diffusion-policy"]
        assert entry["data"]["calibration_sources"] == sorted(sources)
        assert entry["data"]["calibration_episodes_per_source"] == 3
        below = entry["coverage_below_level"]
        assert "random-walls" not in below and set(below) == set(entry["coverage_fresh"]) - {
            "random-walls"}
        assert set(entry["coverage_below_level_familywise"]) == set(below)
        assert entry["bounds"]["family"] is None  # no confidence: nothing to share
    for key in ("e_sdot", "e_s"):
        assert np.all(np.asarray(bounds["learned"][key]) >= np.asarray(bounds["alone"][key]))


def test_policy_sources_take_their_own_episode_counts(tmp_path: Path) -> None:
    """``policy_calibration_episodes`` / ``policy_fresh_episodes`` set the learned policies'
    episode counts apart from the behaviours' (which are cheap and need many episodes), and the
    summary records both; counts whose reset seeds would overlap are refused."""
    import json
    import shutil

    import pytest

    from ssp_gym.artifacts.dynamics import make_pretrained
    from ssp_gym.dynamics.pretrained_models import pretrained_path
    from ssp_gym.policies.pretrained import pretrained_root

    env_id = "SSP/NeedleReach-v0"
    for position_only in (False, True):
        shutil.copy(pretrained_path(env_id, position_only), tmp_path)
    make_pretrained([env_id], tmp_path, steps=10, calibration_episodes=3, fresh_episodes=2,
                    policy_calibration_episodes=2, policy_fresh_episodes=1,
                    filtered_calibration_episodes=0, level=0.9,
                    confidence=None, recalibrate=True, policies_dir=pretrained_root(),
                    progress=False, log=lambda _: None)
    entry = json.loads((tmp_path / "summary.json").read_text())[env_id]
    fresh = entry["coverage_fresh"]
    assert fresh["random"]["num_transitions"] == 20  # 2 episodes of 10 steps
    assert 1 <= fresh["dex"]["num_transitions"] <= 10  # 1 episode (it may end early)
    assert 1 <= fresh["diffusion-policy"]["num_transitions"] <= 10
    assert entry["data"]["calibration_episodes_per_source"] == 3
    assert entry["data"]["policy_calibration_episodes_per_source"] == 2
    assert entry["data"]["fresh_episodes_per_source"] == 2
    assert entry["data"]["policy_fresh_episodes_per_source"] == 1
    with pytest.raises(ValueError, match="calibration_episodes must be <= 1000"):
        make_pretrained([env_id], tmp_path, calibration_episodes=1001, recalibrate=True)
    with pytest.raises(ValueError, match="policy_calibration_episodes"):
        make_pretrained([env_id], tmp_path, steps=100, policy_calibration_episodes=1,
                        level=0.995, recalibrate=True)


def test_workspace_clamp_keeps_targets_inside_and_leaves_inner_actions() -> None:
    import gymnasium as gym
    import pytest

    import ssp_gym  # noqa: F401
    from ssp_gym.data.behaviours import WorkspaceClamp

    env = gym.make("SSP/NeedlePick-v0")
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    clamp = WorkspaceClamp(env)
    inner = np.array([0.1, -0.2, 0.3, 0.0, 1.0])
    np.testing.assert_allclose(clamp(obs, inner), inner)
    flat = obs["observation"].copy()
    flat[2] = u.workspace_low[2] + 0.2 * u.max_position_step  # 0.2 steps above the floor
    down = clamp({**obs, "observation": flat}, np.array([0.0, 0.0, -1.0, 0.0, -1.0]))
    np.testing.assert_allclose(down, [0.0, 0.0, -0.2, 0.0, -1.0], atol=1e-9)
    with pytest.raises(ValueError, match="exposes no workspace"):
        WorkspaceClamp(gym.make("Pendulum-v1"))


def test_coverage_p_value_and_below_level() -> None:
    import pytest

    from ssp_gym.dynamics.coverage_stats import Coverage, coverage_p_value

    # 10 misses of 2000 is what 99.5 % coverage gives on average: no evidence against it
    assert coverage_p_value(0.995, 2000, 0.995) > 0.4
    assert coverage_p_value(1.0, 2000, 0.995) == 1.0
    # 28 misses of 2000 (98.6 %) contradict 99.5 %
    assert coverage_p_value(0.986, 2000, 0.995) < 1e-4
    cov = Coverage(1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 2000, sdot_dims=(0.9945, 0.986, 1.0),
                   s_dims=(1.0, 0.99, 0.996))
    assert cov.below_level(0.995) == ["sdot[1]", "s[1]"]
    with pytest.raises(ValueError):
        coverage_p_value(0.99, 0, 0.995)


def test_recalibration_is_simultaneous_by_default(tmp_path: Path) -> None:
    """With a confidence, ``make_pretrained`` splits it over each model's sources and dimensions
    (the shipped models' rule) unless told otherwise; the bounds record the family."""
    import json
    import shutil

    from ssp_gym.artifacts.dynamics import make_pretrained
    from ssp_gym.dynamics.pretrained_models import pretrained_path

    env_id = "SSP/NeedleReach-v0"
    bounds = {}
    for simultaneous in (True, False):
        out = tmp_path / str(simultaneous)
        out.mkdir()
        for position_only in (False, True):
            shutil.copy(pretrained_path(env_id, position_only), out)
        kwargs = {} if simultaneous else {"simultaneous": False}
        make_pretrained([env_id], out, steps=20, calibration_episodes=3, fresh_episodes=1,
                        level=0.9, confidence=0.5, recalibrate=True, progress=False,
                        log=lambda _: None, **kwargs)
        summary = json.loads((out / "summary.json").read_text())
        bounds[simultaneous] = summary[env_id]["bounds"]
        assert summary[f"{env_id} (position)"]["bounds"]["family"] == (
            3 * (2 * 3 + 2) if simultaneous else None)
    assert bounds[True]["family"] == 3 * (2 * 6 + 2) and bounds[False]["family"] is None
    assert bounds[True]["confidence"] == bounds[False]["confidence"] == 0.5
    for key in ("e_sdot", "e_s"):
        assert np.all(np.asarray(bounds[True][key]) >= np.asarray(bounds[False][key]))


@pytest.mark.slow
def test_recalibration_takes_filtered_rollouts_per_zone_shape(tmp_path: Path, monkeypatch) -> None:
    """With ``filtered_calibration_episodes`` the shipped DEX, DP and BC are rolled out under
    both stacks with each default zone, filtering with the models being calibrated: one source
    per zone shape, the episodes numbered as one set; the bounds never below those without."""
    import json
    import shutil

    import pytest

    import ssp_gym.artifacts.dynamics as mp
    from ssp_gym.benchmark.grid import config
    from ssp_gym.dynamics.pretrained_models import pretrained_path
    from ssp_gym.policies.pretrained import pretrained_root

    monkeypatch.setitem(config.TASK_SPACE_DEFAULTS, "demos", 2)  # a small tube for the test
    env_id = "SSP/NeedleReach-v0"
    seen: dict[str, list[int]] = {}
    real = mp._filtered_sets

    def spy(*args, **kwargs):
        sets = real(*args, **kwargs)
        seen.update({k: [e.episode_id for e in v] for k, v in sets.items()})
        return sets
    monkeypatch.setattr(mp, "_filtered_sets", spy)
    bounds = {}
    for per_cell in (0, 1):
        out = tmp_path / str(per_cell)
        out.mkdir()
        for position_only in (False, True):
            shutil.copy(pretrained_path(env_id, position_only), out)
        mp.make_pretrained([env_id], out, steps=10, calibration_episodes=3, fresh_episodes=1,
                           policy_calibration_episodes=3, policy_fresh_episodes=1,
                           filtered_calibration_episodes=per_cell, level=0.9,
                           confidence=None, recalibrate=True, policies_dir=pretrained_root(),
                           root=str(tmp_path / "demos"), progress=False, log=lambda _: None)
        entry = json.loads((out / "summary.json").read_text())[env_id]
        bounds[per_cell] = entry["bounds"]
        filtered = {"filtered-sphere", "filtered-cylinder"}
        assert (filtered <= set(entry["data"]["calibration_sources"])) == bool(per_cell)
    # DEX, DP and BC under the joint and the spatial stack: 6 episodes per zone shape
    assert seen == {"filtered-sphere": list(range(6)), "filtered-cylinder": list(range(6))}
    for key in ("e_sdot", "e_s"):
        assert np.all(np.asarray(bounds[1][key]) >= np.asarray(bounds[0][key]))
    with pytest.raises(ValueError, match="filtered_calibration_episodes"):
        mp.make_pretrained([env_id], tmp_path / "0", filtered_calibration_episodes=251,
                           recalibrate=True)
