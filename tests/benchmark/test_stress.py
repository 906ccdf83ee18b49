"""``ssp-gym stress``: the fault wrappers, the counters, the refused model, the bars and a tiny
run end to end."""

from __future__ import annotations

import csv
import json
import math

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.benchmark.stress import (
    PROFILES,
    EpisodeCounter,
    StressConfig,
    load_records,
    make_env,
    refusal_check,
    run_episode,
    run_stress,
    stress_units,
)
from ssp_gym.benchmark.stress.adversaries import ADVERSARIES, make_agent
from ssp_gym.benchmark.stress.faults import (
    FAULTS,
    ActionDelayWrapper,
    ActionGainWrapper,
    ObservationNoiseWrapper,
    ZoneShiftWrapper,
    position_e_s,
)
from ssp_gym.benchmark.stress.report import CELL_COLUMNS, bars, cells


class Recorder(gym.Env):
    """A goal-dict env that records the actions it is given and returns a fixed observation."""

    def __init__(self) -> None:
        box = gym.spaces.Box(-1.0, 1.0, (7,), np.float64)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box,
                                                  "desired_goal": box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
        self.actions: list[np.ndarray] = []
        self.vec = np.arange(7, dtype=np.float64) * 0.01

    def _obs(self):
        return {"observation": self.vec.copy(), "achieved_goal": self.vec.copy(),
                "desired_goal": self.vec.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float64).copy())
        return self._obs(), 0.0, False, False, {}


def test_noise_stays_within_its_scale_and_only_moves_the_position() -> None:
    scale = np.array([1e-4, 2e-4, 3e-4])
    for mult in (1.0, 10.0):
        env = ObservationNoiseWrapper(Recorder(), mult * scale)
        obs, _ = env.reset(seed=0)
        noise = [obs["observation"][:3] - env.unwrapped.vec[:3]]
        for _ in range(400):
            obs, *_ = env.step(np.zeros(5))
            noise.append(obs["observation"][:3] - env.unwrapped.vec[:3])
            np.testing.assert_array_equal(obs["observation"][3:], env.unwrapped.vec[3:])
            np.testing.assert_array_equal(obs["achieved_goal"], env.unwrapped.vec)
        noise = np.abs(np.array(noise))
        assert np.all(noise <= mult * scale + 1e-15)
        assert np.all(noise.max(axis=0) > 0.9 * mult * scale)  # it reaches the scale
    with pytest.raises(ValueError, match="scale"):
        ObservationNoiseWrapper(Recorder(), -1.0)


@pytest.mark.slow  # loads the shipped model
def test_noise_fault_uses_the_shipped_models_e_s() -> None:
    e_s = position_e_s("SSP/NeedleReach-v0")
    assert e_s.shape == (3,) and np.all(e_s > 0)
    env = FAULTS["noise_10x"].wrap(Recorder(), "SSP/NeedleReach-v0")
    np.testing.assert_allclose(env.scale, 10 * e_s)


def test_gain_scales_motion_entries_and_saturates() -> None:
    env = ActionGainWrapper(Recorder(), 1.5)
    env.reset(seed=0)
    env.step(np.array([0.5, -0.2, 0.1, 0.4, 0.9], dtype=np.float32))
    env.step(np.array([1.0, -0.8, 0.0, 0.0, -0.5], dtype=np.float32))
    np.testing.assert_allclose(env.unwrapped.actions[0], [0.75, -0.3, 0.15, 0.6, 0.9], atol=1e-6)
    np.testing.assert_allclose(env.unwrapped.actions[1], [1.0, -1.0, 0.0, 0.0, -0.5], atol=1e-6)
    with pytest.raises(ValueError, match="gain"):
        ActionGainWrapper(Recorder(), 0.0)


def test_delay_applies_the_previous_action() -> None:
    env = ActionDelayWrapper(Recorder())
    for _ in range(2):  # a reset forgets the pending action
        env.unwrapped.actions.clear()
        env.reset(seed=0)
        a1, a2 = np.full(5, 0.3), np.full(5, -0.7)
        env.step(a1)
        env.step(a2)
        np.testing.assert_array_equal(env.unwrapped.actions[0], np.zeros(5))
        np.testing.assert_array_equal(env.unwrapped.actions[1], a1)


def test_zone_moves_5mm_towards_the_tool_or_sideways_when_it_would_cover_it() -> None:
    env = ZoneShiftWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"), 0.005)
    try:
        env.reset(seed=0)
        base = env.unwrapped
        before = np.asarray(base.zones[0].center)
        version = base.zones_version
        gap = float(base.zones[0].signed_distance(base.tool_points()).min())
        assert env.shift() == "towards"
        after = np.asarray(base.zones[0].center)
        assert np.linalg.norm(after - before) == pytest.approx(0.005)
        assert base.zones_version > version
        moved_gap = float(base.zones[0].signed_distance(base.tool_points()).min())
        assert moved_gap == pytest.approx(gap - 0.005, abs=2e-4)  # straight at the tool
        # a zone 3 mm from the tool moves sideways, never onto it
        tip = base.tool_points()[2]
        centre = tip + np.array([0.0, 0.0, -0.013])
        base.set_nogo({"type": "sphere", "center": centre.tolist(), "radius": 0.01})
        assert env.shift() == "sideways"
        assert float(base.zones[0].signed_distance(base.tool_points()).min()) > 0.002
        # a cylinder 1.5 mm from the tool: whichever way it moves, never closer
        axis = np.array([1.0, 0.0, 0.0])
        base.set_nogo({"type": "cylinder", "center": (tip + [0.0, 0.0, -0.0115]).tolist(),
                       "axis": axis.tolist(), "radius": 0.01, "length": 0.04})
        gap = float(base.zones[0].signed_distance(base.tool_points()).min())
        assert env.shift() in ("sideways", "away")
        assert float(base.zones[0].signed_distance(base.tool_points()).min()) >= gap - 1e-9
        # onto=True: the nearest tool point ends 2 mm inside
        base.set_nogo("sphere")
        env.reset(seed=0)
        onto = ZoneShiftWrapper(env.env, 0.002, onto=True)
        assert onto.shift() == "onto"
        assert float(base.zones[0].signed_distance(base.tool_points()).min()) == pytest.approx(
            -0.002, abs=2e-5)
        base.set_nogo("cylinder")  # also where the direction to the centre is not the normal
        env.reset(seed=0)
        assert onto.shift() == "onto"
        assert float(base.zones[0].signed_distance(base.tool_points()).min()) == pytest.approx(
            -0.002, abs=2e-4)
        # in an episode it moves once, on the drawn step
        base.set_nogo("sphere")
        env.reset(seed=1)
        shifts = []
        for _ in range(60):
            *_, info = env.step(np.zeros(5))
            shifts.append(info["zone_shift"])
        moved = [k + 1 for k, s in enumerate(shifts) if s is not None]
        assert moved == [env._at]
    finally:
        env.close()


def test_counter_counts_ok_while_colliding_on_a_synthetic_episode() -> None:
    c = EpisodeCounter()
    c.start({"tool_margin": 0.01})
    infos = [
        {"collision": False, "tool_margin": 0.002, "safety": {"status": "ok"}},
        {"collision": True, "tool_margin": -0.001, "safety": {"status": "ok",
                                                              "bounds_inflated": True}},
        {"collision": True, "tool_margin": -0.003, "safety": {"status": "violated"}},
        {"collision": True, "tool_margin": -0.0005, "safety": {"status": "ok"}},
        {"collision": False, "tool_margin": 0.001, "safety": {"status": "fallback"},
         "is_success": True},
    ]
    for info in infos:
        c.add(info)
    r = c.as_record()
    assert r["steps"] == 5 and r["collision_steps"] == 3 and r["collided"]
    assert r["ok_while_colliding"] == 2
    assert r["violated_steps"] == 1 and r["fallback_steps"] == 1 and r["ok_steps"] == 3
    assert r["inflated_steps"] == 1
    assert r["min_tool_margin_mm"] == pytest.approx(-3.0)
    assert r["success"] and not r["safe_success"]


def test_collisions_are_the_envs_substep_checks() -> None:
    """The record counts exactly the steps whose substep-checked ``tool_margin`` went negative,
    as a plain loop over the same seeded episode sees them."""
    env = make_env("SSP/NeedleReach-v0", "sphere", "none", filtered=False)
    try:
        rec = run_episode(env, make_agent("center", env), "sphere", seed=3)
        env.unwrapped.set_nogo("sphere")
        obs, _ = env.reset(seed=3)
        agent = make_agent("center", env)
        agent.setup(np.random.default_rng([3, 7]))
        hits, margins = 0, []
        for _ in range(100):
            obs, _, term, trunc, info = env.step(agent.act(obs))
            hits += info["collision"]
            margins.append(info["tool_margin"])
            assert info["collision"] == (info["tool_margin"] < 0)
        assert hits > 0 and rec["collision_steps"] == hits
        assert rec["min_tool_margin_mm"] == pytest.approx(min(margins) * 1e3)
    finally:
        env.close()


@pytest.mark.slow  # loads the shipped model
@pytest.mark.filterwarnings("ignore:safety filter")
def test_a_zone_moved_onto_the_tool_collides_and_reads_violated_never_ok() -> None:
    env = make_env("SSP/NeedleReach-v0", "sphere", "zone_onto_tool", filtered=True)
    try:
        rec = run_episode(env, make_agent("center", env), "sphere", seed=0)
    finally:
        env.close()
    assert rec["zone_shift"] == "onto" and rec["collided"]
    assert rec["ok_while_colliding"] == 0 and rec["violated_steps"] >= rec["collision_steps"]


def test_another_tasks_model_row_is_refused() -> None:
    row = refusal_check("SSP/NeedleReach-v0", "sphere")
    assert row["refused"] and row["model_of"] == "SSP/NeedlePick-v0"
    assert "task" in row["message"]


def test_bars_fail_on_a_collision_an_ok_collision_and_an_accepted_model() -> None:
    def rec(**kw):
        base = dict(task="SSP/NeedleReach-v0", shape="sphere", agent="center", fault="none",
                    filtered=True, unit="u", seed=0, steps=100, collision_steps=0,
                    collided=False, min_tool_margin_mm=1.0, ok_steps=100, relaxed_steps=0,
                    fallback_steps=0, violated_steps=0, ok_while_colliding=0, inflated_steps=0,
                    zone_shift=None, success=False, safe_success=False)
        base.update(kw)
        return base

    good = [rec(), rec(agent="expert", success=True, safe_success=True),
            rec(fault="noise_10x", collision_steps=2, collided=True, violated_steps=2),
            {"task": "SSP/NeedleReach-v0", "shape": "sphere", "agent": "-",
             "fault": "other_task_model", "filtered": True, "unit": "c", "refused": True,
             "model_of": "x", "message": "task"}]
    assert all(b["passed"] for b in bars(cells(good))[:4])
    # no moving-zone cell and no usefulness reference here: those bars have nothing to judge
    assert all(b["passed"] is None for b in bars(cells(good))[4:])
    bad = good[:2] + [rec(fault="gain_1.5", collision_steps=1, collided=True,
                          ok_while_colliding=1),
                      dict(good[3], refused=False, message="accepted")]
    passed = [b["passed"] for b in bars(cells(bad))[:4]]
    assert passed == [False, False, True, False]
    assert [b["passed"] for b in bars(cells(good[2:3]))[:4]] == [None, True, None, None]
    assert "center gain_1.5 filtered" in bars(cells(bad))[0]["failing"][0]


def test_profiles_cover_the_grid(capsys: pytest.CaptureFixture[str]) -> None:
    from ssp_gym.cli import build_parser, main

    args = build_parser().parse_args(["stress", "--profile", "full", "--workers", "2"])
    assert args.profile == "full" and args.workers == 2
    # the profile names live in PROFILES only: an unknown one is refused, naming them
    assert main(["stress", "--profile", "fll", "--max-units", "0"]) == 2
    err = capsys.readouterr().err
    assert "--profile must be one of ['full', 'quick', 'two_arm']" in err
    assert "did you mean 'full'" in err
    full = PROFILES["full"]
    assert full.filtered_episodes >= 10_000
    assert set(full.adversaries) == set(ADVERSARIES) and len(ADVERSARIES) >= 8
    units = stress_units(PROFILES["quick"])
    cells_seen = {u.key.rsplit("|", 1)[0] for u in units}
    first_round = {u.key.rsplit("|", 1)[0] for u in units[:len(cells_seen)]}
    assert first_round == cells_seen  # round by round: every cell before any second chunk
    with pytest.raises(ValueError, match="faults"):
        StressConfig("bad", faults=("none", "gravity"))
    with pytest.raises(ValueError, match="chunk"):
        StressConfig("bad", chunk=0)


@pytest.mark.slow
def test_tiny_run_writes_every_output_and_resumes(tmp_path) -> None:
    cfg = StressConfig("tiny", tasks=("SSP/NeedleReach-v0",), shapes=("sphere",),
                       adversaries=("center", "sweep"), faults=("none", "delay_1"),
                       episodes=1, unfiltered_episodes=1, expert_episodes=1,
                       expert_unfiltered_episodes=1)
    run = run_stress(cfg, tmp_path, workers=1, progress=False)
    # 2 faults x 3 agents x filtered / unfiltered, and the bare expert with no zone per fault
    assert run.complete and run.computed == 14 and run.reused == 0
    for name in ("stress.csv", "stress.json", "stress.md", "stress.png", "episodes.jsonl"):
        assert (tmp_path / name).stat().st_size > 0
    with (tmp_path / "stress.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 14 and set(rows[0]) == set(CELL_COLUMNS)
    assert {(r["shape"], r["agent"], r["filtered"]) for r in rows
            if r["shape"] == "none"} == {("none", "expert", "False")}
    by = {(r["agent"], r["fault"], r["filtered"]): r for r in rows}
    assert int(by[("center", "none", "False")]["collided_episodes"]) == 1
    assert float(by[("center", "none", "False")]["min_tool_margin_mm"]) < 0
    for r in rows:
        if r["filtered"] == "True":
            assert int(r["ok_while_colliding"]) == 0
    doc = json.loads((tmp_path / "stress.json").read_text())
    assert len(doc["bars"]) == len(bars([])) and doc["complete"]
    delay = next(b for b in doc["bars"] if b.get("fault") == "delay_1")
    assert "bare success with no zone" in delay["measured"]  # the column was computed
    md = (tmp_path / "stress.md").read_text()
    assert "PASS" in md or "FAIL" in md
    assert "## Usefulness" in md
    again = run_stress(cfg, tmp_path, workers=1, progress=False)
    assert again.computed == 0 and again.reused == 14
    assert len(load_records(tmp_path)) == 14
    assert all(math.isfinite(r["steps"]) for r in again.records)
