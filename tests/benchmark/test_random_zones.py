"""Random zones per episode: valid as ``nogo=``, varied, reproducible, and never hit under SSP."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.benchmark import BenchmarkConfig, load_config, run_benchmark
from ssp_gym.benchmark.grid.random_zones import RandomZones, draw_route_zones, episode_zones
from ssp_gym.benchmark.grid.report import random_zones_table, rollout_rows
from ssp_gym.benchmark.grid.runner import cell_specs
from ssp_gym.envs.zones import zone_from_dict

SEEDS = (10_000, 10_001, 10_002, 10_003)


def _zones(task: str, spec: RandomZones) -> list[list[dict]]:
    env = gym.make(task)
    try:
        return [episode_zones(env, s, spec) for s in SEEDS]
    finally:
        env.close()


@pytest.mark.parametrize("task", ["SSP/NeedleReach-v0", "SSP/PegTransfer-v0"])
def test_sampled_zones_are_valid_varied_and_reproducible(task) -> None:
    spec = RandomZones()
    sets = _zones(task, spec)
    assert sets == _zones(task, spec)  # the reset seed alone reproduces them
    assert len({json.dumps(z) for z in sets}) == len(SEEDS)  # every episode its own
    for seed, zones in zip(SEEDS, sets):
        assert 1 <= len(zones) <= 3
        for z in zones:
            zone = zone_from_dict(z)
            assert z["type"] in ("sphere", "cylinder")
            assert 0.003 <= zone.radius <= 0.015
        # valid as nogo=: the env made with these zones starts the zone-free episode
        free, zoned = gym.make(task), gym.make(task, nogo=zones)
        obs_free, _ = free.reset(seed=seed)
        obs_zoned, _ = zoned.reset(seed=seed)
        for key in obs_free:
            np.testing.assert_array_equal(obs_free[key], obs_zoned[key])
        np.testing.assert_array_equal(free.unwrapped.reference_path(),
                                      zoned.unwrapped.reference_path())
        # on or near the route: each zone centre within offset radii (+ its segment) of it
        route = np.vstack([obs_free["observation"][:3], free.unwrapped.reference_path()])
        for z in zones:
            c = np.asarray(z["center"])
            d = min(_segment_distance(c, a, b) for a, b in zip(route[:-1], route[1:]))
            assert d <= spec.offset * z["radius"] + 1e-9
        free.close()
        zoned.close()


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = 0.0 if ab @ ab == 0 else float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def test_spec_is_checked_and_draws_follow_it() -> None:
    for bad, match in [({"count": [0, 2]}, "count"), ({"count": [3, 1]}, "count"),
                       ({"radius": [0.01, 0.005]}, "radius"), ({"shapes": ["cube"]}, "shapes"),
                       ({"offset": -1}, "offset"), ({"size": 1}, "unknown keys"),
                       ({"count": [1.5, 2]}, "count")]:
        with pytest.raises(ValueError, match=match):
            RandomZones.from_dict(bad)
    spec = RandomZones.from_dict({"count": [2, 2], "radius": [0.004, 0.004],
                                  "shapes": ["cylinder"], "offset": 0.0})
    route = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    zones = draw_route_zones(route, spec, np.random.default_rng(0))
    assert len(zones) == 2 and all(z["type"] == "cylinder" for z in zones)
    for z in zones:  # offset 0: the centre on the segment, the axis perpendicular to it
        assert z["center"][1] == pytest.approx(0.0) and z["center"][2] == pytest.approx(0.0)
        assert abs(z["axis"][0]) < 1e-12 and z["radius"] == 0.004
    with pytest.raises(ValueError, match="no segment"):
        draw_route_zones(np.zeros((2, 3)), spec, np.random.default_rng(0))


def test_profile_has_the_budget_and_the_cells_carry_the_spec() -> None:
    cfg = load_config("random-zones")  # the profile's name as the issue spells it
    assert cfg.name == "random_zones" and load_config("random_zones") == cfg
    assert cfg.zones == ["random"] and cfg.constraints == ["joint"]
    assert set(cfg.safety) == {False, True}
    ssp_episodes = len(cfg.tasks) * len(cfg.policies) * len(cfg.seeds) * cfg.rollouts
    assert ssp_episodes >= 2000
    cells = cell_specs(cfg)
    assert all(c["random_zones"] == RandomZones.from_dict(cfg.random_zones).as_dict()
               for c in cells)
    with pytest.raises(ValueError, match="bad \\[random_zones\\] table"):
        BenchmarkConfig.from_dict({"zones": ["random"], "random_zones": {"count": [0, 1]}})


@pytest.mark.slow
def test_ssp_clf_never_collides_with_random_zones(tmp_path) -> None:
    """2 tasks x 3 episodes, CLF bare and under the joint QP: the same zones for both, and no
    SSP collision (counted at physics substeps)."""
    cfg = dataclasses.replace(
        load_config("random_zones"), tasks=["NeedleReach", "GauzeRetrieve"], policies=["clf"],
        pretrained=[], seeds=[0], rollouts=3, workers=1, task_space={"radius": 2.0, "demos": 5})
    run = run_benchmark(cfg, tmp_path, progress=False)
    rows = rollout_rows(run.cells)
    assert len(rows) == 2 * 2 * 3
    assert all(r["collision"] == 0.0 for r in rows if r["safety"])
    by_cell = {(c["cell"]["task"], c["cell"]["safety"]): c["zones"] for c in run.cells}
    for task in ("SSP/NeedleReach-v0", "SSP/GauzeRetrieve-v0"):
        assert by_cell[(task, False)] == by_cell[(task, True)]  # same episodes, same zones
        assert len(by_cell[(task, True)]) == 3
    table = random_zones_table(rows)
    assert "| NeedleReach | SSP-CLF | 3 | 0 |" in table
    assert "## Random zones" in (tmp_path / "results.md").read_text()
    # RESULTS.md's section (benchmarks/write_results.py --random-zones) from the same cells
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "write_results", Path(__file__).parents[2] / "benchmarks" / "write_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    section = "\n".join(module._random_zones_section(tmp_path))
    assert "SSP episodes with a collision: **0 of 6**" in section
    assert "| NeedleReach | SSP-CLF | 3 | 0 |" in section
    assert "shipped pretrained" not in section  # this run has no DP or DEX
