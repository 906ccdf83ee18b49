"""The path-following experiment (ssp_gym.benchmark.paths) on small settings."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from ssp_gym.benchmark.paths import (
    ABLATION_PNG,
    CONTROL_DT,
    JSON_NAME,
    MD_NAME,
    PAPER_BETA,
    PAPER_GAMMA,
    TRAJECTORY_PNG,
    DetourCLFPolicy,
    PathExperimentConfig,
    filter_gain,
    load_result,
    render_markdown,
    run_path_experiment,
    shade_runs,
)
from ssp_gym.policies import CLFPolicy

SMALL = dict(paths=["straight", "circular"], episodes=2, betas=[10, 15], gammas=[5, 10],
             ablation_episodes=1)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("paths")
    result = run_path_experiment(PathExperimentConfig(**SMALL), out, progress=False)
    return result, out


def _stats(row: dict[str, Any]) -> list[float]:
    keys = ("mean_deviation_m", "clf_phase_dev_m", "total_dev_m")
    return [row[k]["mean"] for k in keys if row[k]["mean"] is not None]


@pytest.mark.slow
def test_writes_every_output(small_run: tuple[dict[str, Any], Path]) -> None:
    result, out = small_run
    for name in (JSON_NAME, MD_NAME, TRAJECTORY_PNG, ABLATION_PNG):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for png in (TRAJECTORY_PNG, ABLATION_PNG):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads((out / JSON_NAME).read_text())  # strict JSON: no NaN / inf
    assert on_disk == result
    assert set(on_disk["tracking"]) == {"straight", "circular"}
    assert [r["beta"] for r in on_disk["ablation"]["beta"]] == [10, 15]
    assert [r["gamma"] for r in on_disk["ablation"]["gamma"]] == [5, 10]
    # every episode is kept, with its seed
    eps = on_disk["tracking"]["straight"]["clf_cbf"]["episodes_detail"]
    assert [e["seed"] for e in eps] == [0, 1]
    # the markdown can be regenerated from the JSON alone
    assert render_markdown(load_result(out)) == (out / MD_NAME).read_text()
    md = (out / MD_NAME).read_text()
    assert "Len. (m)" in md and "(mm)" in md and "| Straight |" in md and "| Circular |" in md
    traj = on_disk["trajectory"]
    assert traj["path"] == "circular"
    n = len(traj["clf_cbf"]["safe_margin"])
    assert len(traj["clf_cbf"]["tip"]) == n + 1 and len(traj["clf_cbf"]["intervened"]) == n
    # the figure's zone and path are those of the episode drawn: the tip starts at the path
    assert np.linalg.norm(np.subtract(traj["clf_cbf"]["tip"][0], traj["reference"][0])) < 0.003


@pytest.mark.slow
def test_numbers_are_sane(small_run: tuple[dict[str, Any], Path]) -> None:
    result, _ = small_run
    rows = [r for t in result["tracking"].values() for r in (t["clf_only"], t["clf_cbf"])]
    rows += result["ablation"]["beta"] + result["ablation"]["gamma"]
    for row in rows:
        for v in _stats(row):
            assert math.isfinite(v) and v >= 0.0
        for rate in ("success_rate", "collision_rate", "cbf_step_fraction", "progress"):
            assert 0.0 <= row[rate] <= 1.0
    for path, t in result["tracking"].items():
        assert t["path_length_m"] > 0.05, path
        clf, cbf = t["clf_only"], t["clf_cbf"]
        assert clf["cbf_step_fraction"] == 0.0  # no filter, no CBF phase
        # CLF only tracks the path to well under a few millimetres
        assert clf["mean_deviation_m"]["mean"] < 2e-3, path
        # the filter keeps the tool out of the zone at gamma = 10 and is active near it
        assert cbf["collision_rate"] == 0.0 and cbf["collision_steps"] == 0, path
        assert cbf["min_safe_margin_m"] > 0.0
        assert 0.0 < cbf["cbf_step_fraction"] < 0.5
        assert cbf["cbf_phase_dev_m"]["mean"] > 0.0
    straight = result["tracking"]["straight"]
    assert straight["clf_only"]["success_rate"] == 1.0
    # the detour nominal goes round the zone and still reaches the end of the straight path
    assert straight["clf_cbf"]["success_rate"] == 1.0
    g10 = next(r for r in result["ablation"]["gamma"] if r["gamma"] == 10)
    assert g10["collision_rate"] == 0.0
    g5 = next(r for r in result["ablation"]["gamma"] if r["gamma"] == 5)
    # lower gamma, larger margin
    assert g5["cbf_phase_dev_m"]["mean"] > g10["cbf_phase_dev_m"]["mean"]


def test_detour_policy_is_the_plain_clf_without_zones() -> None:
    env = gym.make("SSP/PathFollow-v0", path="triangular")
    plain, detour = CLFPolicy(env), DetourCLFPolicy(env)
    obs, _ = env.reset(seed=3)
    for _ in range(30):
        a, _ = plain.predict(obs)
        b, _ = detour.predict(obs)
        np.testing.assert_allclose(a, b, atol=1e-12)
        assert not detour.detouring
        obs, *_ = env.step(a)
    env.close()


@pytest.mark.parametrize(
    "table, match",
    [
        ({"episode": 3}, "unknown"),
        ({"paths": ["zigzag"]}, "paths"),
        ({"paths": []}, "empty"),
        ({"paths": "straight"}, "list"),
        ({"episodes": 0}, "episodes"),
        ({"episodes": 2.5}, "integer"),
        ({"gamma": -1.0}, "gamma"),
        ({"gamma": 20.0}, "convex"),
        ({"betas": [5, "x"]}, "betas"),
        ({"gammas": [5, 5]}, "duplicates"),
        ({"nogo": "cube"}, "nogo"),
        ({"ablation_path": "loop"}, "ablation_path"),
        ({"sampled_data": "exact"}, "sampled_data"),
        ({"sampled_data": "zoh"}, "sampled_data"),
        ({"ablation_sampled_data": "exact"}, "ablation_sampled_data"),
        ({"ablation_sampled_data": "convex"}, "gamma"),
        ({"figure_path": "triangular", "paths": ["straight"]}, "figure_path"),
        ({"detour": "yes"}, "detour"),
        ({"seed": True}, "seed"),
    ],
)
def test_bad_config_raises(table: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PathExperimentConfig(**table)


def test_config_from_toml_table() -> None:
    import tomllib

    table = tomllib.loads(
        'paths = ["straight", "circular"]\nepisodes = 3\nbetas = [5, 10]\ngamma = 8\n'
    )
    cfg = PathExperimentConfig(**table)
    assert cfg.paths == ("straight", "circular") and cfg.betas == (5.0, 10.0)
    assert cfg.gamma == 8.0 and cfg.episodes == 3
    assert PathExperimentConfig(**cfg.to_dict()) == cfg
    assert PathExperimentConfig().paths == ("straight", "circular", "triangular")


def test_detour_policy_aims_past_a_blocked_waypoint() -> None:
    from ssp_gym.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(gym.make("SSP/PathFollow-v0", path="straight", nogo="sphere"))
    pol = DetourCLFPolicy(env)
    obs, _ = env.reset(seed=0)
    detoured = False
    for _ in range(60):
        a, _ = pol.predict(obs)
        assert np.all(np.abs(a) <= 1.0 + 1e-9)
        detoured |= pol.detouring
        obs, _, terminated, truncated, info = env.step(a)
        assert not info["collision"]
        if terminated or truncated:
            break
    env.close()
    assert detoured  # the sphere sits on the straight path: its waypoints there are blocked


def test_shade_runs_spans_each_run_once() -> None:
    class Axes:
        def __init__(self) -> None:
            self.spans: list[tuple[float, float, str | None]] = []

        def axvspan(self, lo: float, hi: float, **kw: Any) -> None:
            self.spans.append((lo, hi, kw.get("label")))

    ax = Axes()
    shade_runs(ax, [False, True, True, False, True])
    assert ax.spans == [(1.5, 3.5, "CBF active"), (4.5, 5.5, None)]
    ax = Axes()
    shade_runs(ax, [True], first_step=10)
    assert ax.spans == [(9.5, 10.5, "CBF active")]
    ax = Axes()
    shade_runs(ax, [False, False])
    assert ax.spans == []


def test_paths_is_the_entry_point_of_its_submodules() -> None:
    from ssp_gym.benchmark import paths
    from ssp_gym.benchmark.paths import config as paths_config
    from ssp_gym.benchmark.paths import report as paths_report
    from ssp_gym.benchmark.paths import runs as paths_runs
    from ssp_gym.policies import detour_clf

    for name in paths.__all__:
        assert hasattr(paths, name), name
    assert paths.PathExperimentConfig is paths_config.PathExperimentConfig
    assert paths.run_path_experiment is paths_runs.run_path_experiment
    assert paths.render_markdown is paths_report.render_markdown
    assert paths.DetourCLFPolicy is detour_clf.DetourCLFPolicy
    assert issubclass(paths.DetourCLFPolicy, CLFPolicy)


#: The circular path (14.4 cm) must be done in well under the env's 100-step limit.
CIRCLE_STEPS = 70


def _steps_to_finish(env: gym.Env, pol: CLFPolicy, seed: int) -> tuple[int | None, int]:
    """(first step with success or None, steps with a collision) of one episode."""
    obs, _ = env.reset(seed=seed)
    collisions = 0
    for t in range(CIRCLE_STEPS):
        action, _ = pol.predict(obs, episode_start=np.array([t == 0]))
        obs, _, terminated, truncated, info = env.step(action)
        collisions += bool(info["collision"])
        if info["is_success"]:
            return t + 1, collisions
        if terminated or truncated:
            break
    return None, collisions


@pytest.mark.parametrize("nogo", [None, "sphere", "cylinder"])
def test_clf_follower_completes_the_circular_path(nogo: str | None) -> None:
    """Bare, the plain follower finishes the circle; under the filter with the env's default
    zone on the circle, the experiment's nominal (the detour follower) does, without a
    collision at any physics substep."""
    from ssp_gym.wrappers import SafetyFilterWrapper

    env = gym.make("SSP/PathFollow-v0", path="circular", nogo=nogo)
    if nogo is None:
        pol: CLFPolicy = CLFPolicy(env)
    else:
        env = SafetyFilterWrapper(env)
        pol = DetourCLFPolicy(env)
    for seed in (0, 1):
        done_at, collisions = _steps_to_finish(env, pol, seed)
        assert done_at is not None, (nogo, seed)
        assert collisions == 0
    env.close()


def test_clf_follower_looks_ahead_on_dense_paths() -> None:
    """With only the 1 mm switching threshold the follower advances one 1 mm waypoint per
    step and does not finish the circle in the episode; the via radius is its look-ahead."""
    env = gym.make("SSP/PathFollow-v0", path="circular")
    slow, _ = _steps_to_finish(env, CLFPolicy(env, via_radius=0.0), 0)
    fast, _ = _steps_to_finish(env, CLFPolicy(env), 0)
    env.close()
    assert slow is None and fast is not None


def test_zoh_gain_is_the_discrete_time_condition_for_every_gamma() -> None:
    for gamma in (5.0, 10.0, 25.0, 100.0):
        applied, mode = filter_gain(gamma, "zoh")
        assert mode == "convex"  # the wrapper's default rows
        assert 0.0 < applied * CONTROL_DT < 1.0  # never refused by the convex condition
        # (1 - gamma' dt) is the decay the continuous condition allows over one held period
        assert math.isclose(1.0 - applied * CONTROL_DT, math.exp(-gamma * CONTROL_DT))
    assert filter_gain(25.0, "none") == (25.0, "none")
    gains = [filter_gain(g, "zoh")[0] for g in (5.0, 10.0, 15.0, 20.0, 25.0)]
    assert gains == sorted(gains)  # a larger gamma still lets the tool nearer


@pytest.mark.slow
def test_gamma_25_never_collides_in_the_ablation(tmp_path: Path) -> None:
    """The ablation's largest gain, with its default sampled-data handling: no episode puts the
    tool into the zone at any physics substep (the continuous-time condition alone did)."""
    cfg = PathExperimentConfig(paths=["straight"], figure_path="straight", episodes=1,
                               betas=[15], gammas=[25], ablation_episodes=3)
    assert cfg.ablation_sampled_data == "zoh"
    result = run_path_experiment(cfg, tmp_path, progress=False)
    row = result["ablation"]["gamma"][0]
    assert row["gamma"] == 25 and row["filter_gamma"] < 1.0 / CONTROL_DT
    assert row["episodes"] == 3
    assert row["collision_steps"] == 0 and row["collision_rate"] == 0.0
    assert all(not e["collision"] for e in row["episodes_detail"])
    assert row["min_safe_margin_m"] > 0.0
    assert row["success_rate"] > 0.0
    md = (tmp_path / MD_NAME).read_text()
    # the gains are reported next to the paper's
    assert f"the paper's: beta = {PAPER_BETA:g}" in md and f"picks gamma = {PAPER_GAMMA:g}" in md
    assert "| 25 | 9.18 |" in md and "| 4.83e-02 |" in md  # gamma, filter gain, paper margin
