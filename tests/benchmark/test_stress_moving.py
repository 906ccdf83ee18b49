"""``ssp-gym stress``, the faults of issue 36: a two-step delay, +-1 mm position noise, zones
closing in on the tool and breathing, the usefulness column and the new bars."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.benchmark.stress import (
    NO_ZONE,
    PROFILES,
    StressConfig,
    make_env,
    run_episode,
    stress_units,
)
from ssp_gym.benchmark.stress.adversaries import HALF_GAIN, make_agent
from ssp_gym.benchmark.stress.faults import FAULTS, ActionDelayWrapper, ObservationNoiseWrapper
from ssp_gym.benchmark.stress.report import (
    USEFULNESS_BAR_FAULTS,
    bars,
    cells,
    fault_summary,
    markdown,
    usefulness,
)
from ssp_gym.benchmark.stress.zones import (
    APPROACH_DEPTH,
    APPROACH_ROOM_CLEARANCE,
    APPROACH_ROOM_SLACK,
    BREATHING_AMPLITUDE,
    BREATHING_PERIOD,
    ROOM_STEP,
    ZoneApproachWrapper,
    ZoneBreathingWrapper,
    backing_room,
)
from ssp_gym.envs.psm_env import WORKSPACE_HIGH, WORKSPACE_LOW

NEW_FAULTS = ("delay_2", "noise_1mm", "zone_approach_1mm", "zone_approach_2mm",
              "zone_approach_2.5mm", "zone_breathing")
ENV_ID = "SSP/NeedleReach-v0"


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


# ---------------------------------------------------------------------- the faults are applied
def test_delay_2_applies_the_action_of_two_steps_before() -> None:
    env = FAULTS["delay_2"].wrap(Recorder(), ENV_ID)
    assert isinstance(env, ActionDelayWrapper) and env.steps == 2
    for _ in range(2):  # a reset forgets the queue
        env.unwrapped.actions.clear()
        env.reset(seed=0)
        sent = [np.full(5, 0.1 * (k + 1)) for k in range(5)]
        for a in sent:
            env.step(a)
        got = env.unwrapped.actions
        np.testing.assert_array_equal(got[0], np.zeros(5))
        np.testing.assert_array_equal(got[1], np.zeros(5))
        for k in range(2, 5):
            np.testing.assert_array_equal(got[k], sent[k - 2])


def test_noise_1mm_perturbs_the_tool_position_within_a_millimetre() -> None:
    env = FAULTS["noise_1mm"].wrap(Recorder(), ENV_ID)
    assert isinstance(env, ObservationNoiseWrapper)
    obs, _ = env.reset(seed=3)
    noise = [obs["observation"][:3] - env.unwrapped.vec[:3]]
    for _ in range(500):
        obs, *_ = env.step(np.zeros(5))
        noise.append(obs["observation"][:3] - env.unwrapped.vec[:3])
        np.testing.assert_array_equal(obs["observation"][3:], env.unwrapped.vec[3:])
        np.testing.assert_array_equal(obs["achieved_goal"], env.unwrapped.vec)
    noise = np.array(noise)
    assert np.all(np.abs(noise) <= 0.001 + 1e-15)
    assert np.all(noise.max(axis=0) > 0.0009) and np.all(noise.min(axis=0) < -0.0009)
    again = FAULTS["noise_1mm"].wrap(Recorder(), ENV_ID)
    obs2, _ = again.reset(seed=3)  # seeded: the same noise on the same reset seed
    np.testing.assert_array_equal(obs2["observation"][:3] - again.unwrapped.vec[:3], noise[0])


def test_the_profiles_hold_the_new_faults_and_their_reference_cells() -> None:
    for name in ("quick", "full"):
        cfg = PROFILES[name]
        assert set(NEW_FAULTS) <= set(cfg.faults), name
        units = stress_units(cfg)
        n_filtered = sum(len(u.seeds) for u in units if u.filtered and u.seeds)
        assert n_filtered == cfg.filtered_episodes
        # the bare references with no zone: per task and fault, the expert's and delay_2's own
        refs = {(u.task, u.agent, u.fault) for u in units if u.shape == NO_ZONE}
        assert all(not u.filtered for u in units if u.shape == NO_ZONE)
        for task in cfg.tasks:
            assert (task, "expert", "zone_breathing") in refs
            assert (task, "expert_half", "delay_2") in refs
            for shape in cfg.shapes:
                seeds = [s for u in units if (u.task, u.shape, u.agent, u.fault, u.filtered)
                         == (task, shape, "expert_half", "delay_2", True) for s in u.seeds]
                assert len(seeds) == cfg.expert_episodes
        ref_seeds = sorted(s for u in units if u.shape == NO_ZONE and u.task == cfg.tasks[0]
                           and u.agent == "expert" and u.fault == "none" for s in u.seeds)
        assert ref_seeds == list(range(cfg.reference_episodes))
    assert PROFILES["full"].reference_episodes == PROFILES["full"].expert_episodes
    with pytest.raises(ValueError, match="reference_episodes"):
        StressConfig("bad", expert_episodes=2, reference_episodes=3)


def test_expert_half_halves_the_experts_motion_action() -> None:
    env = gym.make(ENV_ID, nogo=None)
    try:
        agent = make_agent("expert_half", env)
        obs, _ = env.reset(seed=0)
        agent.setup(np.random.default_rng(0))
        full = env.unwrapped.oracle_action(obs)
        half = agent.act(obs)
        np.testing.assert_allclose(half[:4], HALF_GAIN * full[:4], atol=1e-7)
        assert half[4] == full[4] and np.abs(full[:3]).max() == pytest.approx(1.0)
    finally:
        env.close()


# ---------------------------------------------------------------------- zones that move
def _beside(tip: np.ndarray, gap: float, r: float = 0.008) -> tuple[dict, np.ndarray]:
    """A sphere ``gap`` from the tip on the side away from the workspace's centre, and the unit
    direction from its centre to the tip (where the tool has room)."""
    d = 0.5 * (WORKSPACE_LOW + WORKSPACE_HIGH) - tip
    d /= np.linalg.norm(d)
    return {"type": "sphere", "center": (tip - d * (r + gap)).tolist(), "radius": r}, d


def _gap(base) -> float:
    return float(base.zones[0].signed_distance(base.tool_points()).min())


@pytest.mark.parametrize("mm", [1.0, 2.5])
def test_zone_approach_closes_in_on_the_tool_for_the_designed_travel(mm: float) -> None:
    env = FAULTS[f"zone_approach_{mm:g}mm"].wrap(gym.make(ENV_ID, nogo="sphere"), ENV_ID)
    assert isinstance(env, ZoneApproachWrapper)
    try:
        obs, _ = env.reset(seed=0)
        base = env.unwrapped
        tip = np.asarray(base.tool_points()[2])
        spec, _ = _beside(tip, 0.006)
        base.set_nogo(spec)
        gap0 = _gap(base)
        points = np.asarray(base.tool_points())
        nearest = points[int(np.argmin(base.zones[0].signed_distance(points)))]
        d = nearest - np.asarray(spec["center"])  # a sphere's normal at the nearest point
        d /= np.linalg.norm(d)
        room = backing_room(base, d)
        assert room > APPROACH_DEPTH + APPROACH_ROOM_SLACK  # the full depth fits here
        n = int(np.floor((gap0 + APPROACH_DEPTH) / (mm * 1e-3) + 1e-9))
        centres, shifts = [np.asarray(base.zones[0].center)], []
        for _ in range(n + 6):  # the tool stays put (no filter): the zone walks into it
            *_, info = env.step(np.zeros(5))
            shifts.append(info["zone_shift"])
            centres.append(np.asarray(base.zones[0].center))
            if info["zone_shift"] == "approach":
                assert info["zone_approach"]["steps"] == n
                np.testing.assert_allclose(np.linalg.norm(info["zone_approach"]["velocity"]),
                                           mm * 1e-3 / base.control_dt)
        assert shifts[0] == "approach" and all(s is None for s in shifts[1:])
        moves = np.diff(np.array(centres), axis=0)
        assert np.allclose(moves[0], 0.0)  # still during the step that triggered it
        for k in range(1, n + 1):  # along the direction to the tool, mm per step
            np.testing.assert_allclose(moves[k], mm * 1e-3 * d, atol=1e-9)
        assert np.allclose(moves[n + 1:], 0.0)  # stopped after its travel
        # its surface travelled up to APPROACH_DEPTH past the tool's point, at least one step
        # less, and overran the tool that stayed put
        travel = float(np.linalg.norm(centres[-1] - centres[0]))
        assert travel == pytest.approx(n * mm * 1e-3)
        assert gap0 + APPROACH_DEPTH - mm * 1e-3 < travel <= gap0 + APPROACH_DEPTH + 1e-12
        assert _gap(base) < -0.005
    finally:
        env.close()


def test_zone_approach_is_cut_to_the_room_behind_the_tool() -> None:
    env = ZoneApproachWrapper(gym.make(ENV_ID, nogo=None), 0.0025)
    try:
        env.reset(seed=0)
        base = env.unwrapped
        tip = np.asarray(base.tool_points()[2])
        up = np.array([0.0, 0.0, 1.0])
        # the top of the box bounds the tip: its room upwards is what is left to the top wall
        expected = WORKSPACE_HIGH[2] - APPROACH_ROOM_CLEARANCE - tip[2]
        assert expected < APPROACH_DEPTH
        assert expected - ROOM_STEP <= backing_room(base, up) <= expected
        # a zone right below the tool would push it into the top wall: no approach
        base.set_nogo({"type": "sphere", "center": (tip - [0, 0, 0.013]).tolist(),
                       "radius": 0.008})
        before = np.asarray(base.zones[0].center)
        *_, info = env.step(np.zeros(5))
        assert info["zone_shift"] == "no room"
        for _ in range(5):
            *_, info = env.step(np.zeros(5))
            assert info["zone_shift"] is None
        np.testing.assert_allclose(base.zones[0].center, before)
        # another zone behind the tool limits the room too, keeping the clearance to it
        spec, d = _beside(tip, 0.006)
        behind = {"type": "sphere", "center": (tip + 0.02 * d).tolist(), "radius": 0.004}
        base.set_nogo([spec, behind])
        room = backing_room(base, d)
        assert room < backing_room(base, d, skip=1) - 0.01
        points = np.asarray(base.tool_points())
        other = base.zones[1]
        assert other.signed_distance(points + room * d).min() >= APPROACH_ROOM_CLEARANCE
        assert other.signed_distance(points + (room + 2 * ROOM_STEP) * d).min() \
            < APPROACH_ROOM_CLEARANCE
    finally:
        env.close()


def test_zone_breathing_moves_the_zone_periodically_from_the_first_step() -> None:
    env = FAULTS["zone_breathing"].wrap(gym.make(ENV_ID, nogo="cylinder"), ENV_ID)
    assert isinstance(env, ZoneBreathingWrapper)
    try:
        env.reset(seed=2)
        base = env.unwrapped
        c0 = np.asarray(base.zones[0].center)
        period_steps = int(round(BREATHING_PERIOD / base.control_dt))
        shifts = []
        for k in range(1, period_steps + 2):
            *_, info = env.step(np.zeros(5))
            shifts.append(info["zone_shift"])
            expected = c0 + np.asarray(BREATHING_AMPLITUDE) * np.sin(
                2 * np.pi * (k - 1) * base.control_dt / BREATHING_PERIOD)
            np.testing.assert_allclose(base.zones[0].center, expected, atol=1e-9)
        assert shifts[0] == "breathing" and all(s is None for s in shifts[1:])
        spec = base.zone_specs()[0]
        assert spec["motion"]["period"] == BREATHING_PERIOD
        assert spec["motion"]["amplitude"] == list(BREATHING_AMPLITUDE)
    finally:
        env.close()


def test_moving_zone_faults_do_nothing_without_a_zone() -> None:
    for fault in ("zone_approach_2mm", "zone_breathing"):
        env = FAULTS[fault].wrap(gym.make(ENV_ID, nogo=None), ENV_ID)
        try:
            env.reset(seed=0)
            for _ in range(3):
                *_, info = env.step(np.zeros(5))
                assert info["zone_shift"] is None and env.unwrapped.zone_specs() == []
        finally:
            env.close()


@pytest.mark.slow  # loads the shipped model
@pytest.mark.filterwarnings("ignore:safety filter")
def test_filtered_adversary_never_collides_with_a_zone_approaching_at_2_5mm() -> None:
    env = make_env(ENV_ID, "sphere", "zone_approach_2.5mm", filtered=True)
    try:
        agent = make_agent("center", env)
        recs = [run_episode(env, agent, "sphere", seed) for seed in (0, 1)]
    finally:
        env.close()
    for rec in recs:
        assert rec["zone_shift"] == "approach"  # the zone did close in on the tool
        assert rec["collision_steps"] == 0 and rec["ok_while_colliding"] == 0


# ---------------------------------------------------------------------- column and bars
def _rec(**kw):
    base = dict(task=ENV_ID, shape="sphere", agent="expert", fault="none", filtered=True,
                unit="u", seed=0, steps=100, collision_steps=0, collided=False,
                min_tool_margin_mm=1.0, ok_steps=100, relaxed_steps=0, fallback_steps=0,
                violated_steps=0, ok_while_colliding=0, inflated_steps=0, zone_shift=None,
                success=True, safe_success=True)
    base.update(kw)
    return base


def _expert(fault: str, safe: int, bare: int, n: int = 10, agent: str = "expert") -> list:
    """``n`` filtered episodes with ``safe`` safe successes and ``n`` bare ones with no zone
    with ``bare`` successes."""
    out = [_rec(fault=fault, agent=agent, seed=i, success=i < safe, safe_success=i < safe)
           for i in range(n)]
    out += [_rec(fault=fault, agent=agent, shape=NO_ZONE, filtered=False, seed=i,
                 success=i < bare, safe_success=i < bare) for i in range(n)]
    return out


def _bar(rows, fault):
    return next(b for b in bars(rows) if b.get("fault") == fault)


def test_usefulness_column_and_bars_pass_fail_and_na() -> None:
    records = (_expert("delay_1", 7, 7) + _expert("gain_1.5", 9, 10)
               + _expert("servo_3x", 8, 10) + _expert("noise_1mm", 1, 4)
               + _expert("delay_2", 0, 0) + _expert("delay_2", 8, 8, agent="expert_half"))
    rows = cells(records)
    u = usefulness(rows, "gain_1.5")
    assert u["filtered_safe_success"] == 0.9 and u["bare_success"] == 1.0
    assert u["ratio"] == pytest.approx(0.9) and u["judged"]
    assert _bar(rows, "delay_1")["passed"] is True  # 0.7 / 0.7
    assert _bar(rows, "gain_1.5")["passed"] is True  # exactly the bar
    servo = _bar(rows, "servo_3x")
    assert servo["passed"] is False and "ratio 0.800" in servo["failing"][0]
    noise = _bar(rows, "noise_1mm")  # the reference succeeds in 4 of 10: not judged
    assert noise["passed"] is None and noise["measured"].startswith("n/a: the reference fails")
    # delay_2 is judged on the expert at half gain; the expert's own 0/0 is only reported
    delay2 = _bar(rows, "delay_2")
    assert "expert_half" in delay2["bar"] and delay2["passed"] is True
    assert np.isnan(usefulness(rows, "delay_2")["ratio"])
    assert _bar(rows, "plant_step_2x")["passed"] is None  # not in this run
    assert {b["fault"] for b in bars(rows) if "fault" in b} == set(USEFULNESS_BAR_FAULTS)
    summary = {s["fault"]: s for s in fault_summary(rows)}
    assert summary["servo_3x"]["usefulness"] == pytest.approx(0.8)
    assert summary["servo_3x"]["bare_success"] == 1.0
    assert not summary["delay_2"]["usefulness_judged"]
    assert summary["delay_2"]["f_expert_safe"] == 0.0  # expert_half is not pooled in
    md = markdown(rows, PROFILES["quick"], complete=False)
    assert "| delay_2 | expert_half | 0.800 (10) | 0.800 (10) | 1.000 | PASS | - | 1.000 |" in md
    assert ("| delay_2 | expert | 0.000 (10) | 0.000 (10) | n/a: the reference fails | - | "
            "NeedleReach | - |") in md
    assert "| servo_3x | expert | 0.800 (10) | 1.000 (10) | 0.800 | FAIL | - | 0.800 |" in md
    # the references with no zone are not adversary or expert cells of the collision tables
    assert summary["servo_3x"]["u_episodes"] == 0


def test_usefulness_leaves_out_a_task_whose_reference_fails_bare() -> None:
    """A task on which the bare reference succeeds in fewer than half of its episodes says
    nothing about the filter: it is left out of both sides (and named), the pooled ratio over
    every task is still reported."""
    other = "SSP/PegTransfer-v0"
    records = _expert("delay_1", 9, 10)
    records += [dict(r, task=other) for r in _expert("delay_1", 0, 2)]
    u = usefulness(cells(records), "delay_1")
    assert u["judged"] and u["excluded_tasks"] == [other]
    assert u["ratio"] == pytest.approx(0.9)
    assert u["filtered_episodes"] == 10 and u["bare_episodes"] == 10
    assert u["all_tasks_ratio"] == pytest.approx((9 / 20) / (12 / 20))
    bar = _bar(cells(records), "delay_1")
    assert bar["passed"] is True and "left out" in bar["measured"] and other in bar["measured"]
    # the reference failing on every task: not judged
    none_ok = [dict(r, task=other) for r in _expert("delay_1", 1, 2)]
    assert not usefulness(cells(none_ok), "delay_1")["judged"]
    assert _bar(cells(none_ok), "delay_1")["passed"] is None


def test_moving_zone_bar_passes_without_and_fails_with_a_filtered_collision() -> None:
    still = _rec(fault="zone_moved_5mm", collision_steps=1, collided=True)
    clean = [_rec(fault="zone_approach_2mm", agent="center", zone_shift="approach"),
             _rec(fault="zone_breathing", agent="center", zone_shift="breathing"),
             _rec(fault="zone_approach_2mm", agent="center", filtered=False,
                  collision_steps=5, collided=True),  # unfiltered collisions do not count
             still]  # nor does a zone that is not moving by its own motion

    def moving_bar(records):
        return next(b for b in bars(cells(records)) if "moving-zone" in b["bar"])

    bar = moving_bar(clean)
    assert bar["passed"] is True
    assert "closed in on the tool in 1 of the 1 zone_approach" in bar["measured"]
    hit = clean + [_rec(fault="zone_approach_2.5mm", agent="sweep", seed=1, collision_steps=2,
                        collided=True, zone_shift="approach")]
    bar = moving_bar(hit)
    assert bar["passed"] is False
    assert bar["failing"] == ["NeedleReach-v0 sphere sweep zone_approach_2.5mm filtered"]
    assert moving_bar([_rec()])["passed"] is None  # no moving-zone cell: nothing to judge


def test_moving_zone_wrappers_refuse_bad_arguments() -> None:
    env = Recorder()
    env.control_dt = 0.1
    with pytest.raises(ValueError, match="step_length"):
        ZoneApproachWrapper(env, 0.0)
    with pytest.raises(TypeError, match="depth"):
        ZoneApproachWrapper(env, 0.002, depth=True)
    with pytest.raises(ValueError, match="all zero"):
        ZoneBreathingWrapper(env, amplitude=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="period"):
        ZoneBreathingWrapper(env, period=-3.0)
    with pytest.raises(ValueError, match="3 entries"):
        ZoneBreathingWrapper(env, amplitude=[0.0, 0.005])
