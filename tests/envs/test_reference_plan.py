"""Each task's reference plan: the route of ``reference_path()``, its gripper events in order and
at the task's poses, all computed from what the first observation shows."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.envs.plan import GripperEvent, ReferencePlan
from ssp_gym.envs.tasks._common import fold_half_turn
from ssp_gym.envs.tasks.peg_transfer import GRASP_OFFSET, RELEASE_DZ

SEEDS = (0, 1, 2)


@pytest.mark.parametrize("task", ["NeedlePick", "GauzeRetrieve"])
def test_pick_plan_grasps_the_object_it_sees_at_reset(task: str) -> None:
    env = gym.make(f"SSP/{task}-v0")
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        o = obs["observation"]
        plan = env.unwrapped.reference_plan()
        np.testing.assert_array_equal(plan.waypoints, env.unwrapped.reference_path())
        np.testing.assert_allclose(plan.waypoints[0], o[0:3], atol=1e-6)  # the tool start
        np.testing.assert_allclose(plan.waypoints[-1], obs["desired_goal"])
        assert [(e.kind, e.waypoint) for e in plan.events] == [("open", 0), ("close", 2)]
        grasp = plan.events[1]
        np.testing.assert_allclose(plan.waypoints[grasp.waypoint], o[7:10])  # at the object
        assert grasp.within <= env.unwrapped.grasp_radius  # closing there takes hold
        # the approach point is straight above the object
        np.testing.assert_allclose(plan.waypoints[1][:2], o[7:9])
        assert plan.waypoints[1][2] > o[9]
        np.testing.assert_allclose(plan.yaw, fold_half_turn(float(o[13])))
        assert o[plan.grasp_flag] == 0.0  # the flag entry: not held at reset
    env.close()


def test_peg_plan_grasps_lifts_and_releases_over_the_target_peg() -> None:
    env = gym.make("SSP/PegTransfer-v0")
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        o = obs["observation"]
        plan = env.unwrapped.reference_plan()
        np.testing.assert_array_equal(plan.waypoints, env.unwrapped.reference_path())
        last = len(plan.waypoints) - 1
        assert [(e.kind, e.waypoint) for e in plan.events] == [
            ("open", 0), ("close", 2), ("open", last)]
        np.testing.assert_allclose(plan.waypoints[2], o[0:3] + o[10:13], atol=1e-9)
        release = obs["desired_goal"] + GRASP_OFFSET + [0.0, 0.0, RELEASE_DZ]
        np.testing.assert_allclose(plan.waypoints[last], release)
        # carried above the grasp height between grasp and release
        assert np.all(plan.waypoints[3:last, 2] > plan.waypoints[2, 2])
        np.testing.assert_array_equal(plan.yaw, 0.0)
        assert o[plan.grasp_flag] == 0.0
    env.close()


@pytest.mark.parametrize("env_id, kwargs", [("SSP/NeedleReach-v0", {}),
                                            ("SSP/PathFollow-v0", {"path": "circular"})])
def test_plans_without_a_grasp_have_no_events(env_id: str, kwargs: dict) -> None:
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=0)
    plan = env.unwrapped.reference_plan()
    assert plan.events == () and plan.grasp_flag is None
    np.testing.assert_array_equal(plan.waypoints, env.unwrapped.reference_path())
    np.testing.assert_allclose(plan.yaw, obs["observation"][5], atol=1e-9)
    assert plan.legs() == [(0, len(plan.waypoints) - 1)]
    env.close()


def test_plan_legs_cut_at_events() -> None:
    w = np.zeros((6, 3))
    plan = ReferencePlan(w, np.zeros(6), (GripperEvent(0, "open"), GripperEvent(2, "close"),
                                          GripperEvent(5, "open")), grasp_flag=13)
    assert plan.legs() == [(0, 2), (2, 5)]
    assert plan.event_at(2).kind == "close" and plan.event_at(3) is None
    assert plan.same_route(ReferencePlan(w.copy(), np.zeros(6), plan.events, grasp_flag=13))
    assert not plan.same_route(ReferencePlan(w + 1e-3, np.zeros(6), plan.events, grasp_flag=13))


@pytest.mark.parametrize("kwargs, error, match", [
    ({"waypoints": np.zeros((3, 2))}, ValueError, "waypoints"),
    ({"yaw": np.zeros(2)}, ValueError, "yaw"),
    ({"events": (GripperEvent(2, "close"), GripperEvent(1, "open"))}, ValueError, "increasing"),
    ({"events": (GripperEvent(3, "close"),)}, ValueError, "waypoint 3"),
    ({"events": (GripperEvent(1, "close"),), "grasp_flag": None}, ValueError, "grasp_flag"),
    ({"events": ("close",)}, TypeError, "GripperEvent"),
])
def test_bad_plans_raise(kwargs: dict, error: type, match: str) -> None:
    args = {"waypoints": np.zeros((3, 3)), "yaw": np.zeros(3), "events": (), "grasp_flag": 5}
    args.update(kwargs)
    with pytest.raises(error, match=match):
        ReferencePlan(**args)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"waypoint": -1}, ValueError, "waypoint"),
    ({"waypoint": 1.0}, TypeError, "waypoint"),
    ({"kind": "grip"}, ValueError, "kind"),
    ({"within": 0.0}, ValueError, "within"),
    ({"yaw_within": float("nan")}, ValueError, "yaw_within"),
])
def test_bad_events_raise(kwargs: dict, error: type, match: str) -> None:
    args = {"waypoint": 1, "kind": "close"}
    args.update(kwargs)
    with pytest.raises(error, match=match):
        GripperEvent(**args)


def test_plan_is_built_once_per_episode_and_read_only() -> None:
    env = gym.make("SSP/NeedlePick-v0")
    obs, _ = env.reset(seed=0)
    plan = env.unwrapped.reference_plan()
    env.step(np.zeros(5))
    assert env.unwrapped.reference_plan() is plan  # followers may compare by identity
    with pytest.raises(ValueError):
        plan.waypoints[0, 0] = 1.0  # shared: nobody may change it
    env.reset(seed=1)
    other = env.unwrapped.reference_plan()
    assert other is not plan and not other.same_route(plan)
    env.close()


# ---------------------------------------------------------------- two arms: a plan per arm
from ssp_gym.envs.plan import ArmWait, MultiArmPlan  # noqa: E402
from ssp_gym.envs.tasks.bi_peg_transfer import GRASP_OFFSETS, GRASP_YAWS  # noqa: E402


def test_needle_regrasp_plan_hands_over_what_the_first_observation_shows() -> None:
    env = gym.make("SSP/NeedleRegrasp-v0")
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        o = obs["observation"]
        plan = env.unwrapped.reference_plan()
        assert isinstance(plan, MultiArmPlan) and plan.n_arms == 2
        psm1, psm2 = plan.arms
        assert (psm1.grasp_flag, psm2.grasp_flag) == (24, 25)
        assert o[24] == 1.0 and o[25] == 0.0  # psm1 holds at reset
        np.testing.assert_allclose(psm1.waypoints[0], o[0:3], atol=1e-6)  # it holds there
        np.testing.assert_allclose(psm2.waypoints[0], o[7:10], atol=1e-6)  # psm2's start
        grasp2 = o[7:10] + o[21:24]
        np.testing.assert_allclose(psm2.waypoints[2], grasp2, atol=1e-6)
        assert psm2.events[1].kind == "close" and psm2.events[1].waypoint == 2
        assert psm2.events[1].within <= env.unwrapped.grasp_radius
        # carried: the needle centre (grasp point + centre - grasp point) ends at the goal
        np.testing.assert_allclose(psm2.waypoints[-1] + (o[14:17] - grasp2),
                                   obs["desired_goal"][:3], atol=1e-6)
        assert [(e.kind, e.waypoint) for e in psm1.events] == [("close", 0), ("open", 1)]
        # the handover: psm1 opens once psm2 holds, psm2 leaves once psm1 let go
        assert plan.waits == (ArmWait(0, 1, 1, 2, "done"), ArmWait(1, 3, 0, 1, "done"))
        np.testing.assert_allclose(psm1.yaw, fold_half_turn(float(o[17])))
        np.testing.assert_array_equal(env.unwrapped.reference_path(1), psm2.waypoints)
        padded = env.unwrapped.reference_path()
        assert padded.shape == (2, 5, 3)
        np.testing.assert_array_equal(padded[0, 3:], np.repeat(psm1.waypoints[-1:], 2, axis=0))
    env.close()


def test_bi_peg_plan_picks_hands_over_over_the_midline_and_places() -> None:
    env = gym.make("SSP/BiPegTransfer-v0")
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        o = obs["observation"]
        plan = env.unwrapped.reference_plan()
        psm1, psm2 = plan.arms
        np.testing.assert_allclose(psm1.waypoints[2], o[0:3] + o[18:21], atol=1e-9)
        hand1, hand2 = psm1.waypoints[4], psm2.waypoints[2]
        # both grasp the block at the same handover point over the midline (y = 0)
        np.testing.assert_allclose(hand1 - GRASP_OFFSETS[0], hand2 - GRASP_OFFSETS[1])
        assert abs((hand1 - GRASP_OFFSETS[0])[1]) < 1e-12
        release = psm2.waypoints[-1] - GRASP_OFFSETS[1]
        np.testing.assert_allclose(release[:2], obs["desired_goal"][:2])
        assert [(e.kind, e.waypoint) for e in psm1.events] == [
            ("open", 0), ("close", 2), ("open", 4)]
        assert [(e.kind, e.waypoint) for e in psm2.events] == [
            ("open", 0), ("close", 2), ("open", 5)]
        assert [(w.arm, w.waypoint, w.other, w.other_waypoint, w.until) for w in plan.waits] == [
            (0, 4, 1, 2, "done"), (1, 1, 0, 4, "reached"), (1, 3, 0, 4, "done")]
        np.testing.assert_array_equal(psm1.yaw, GRASP_YAWS[0])
        np.testing.assert_array_equal(psm2.yaw, GRASP_YAWS[1])
        assert plan.legs(1) == [(0, 1), (1, 2), (2, 3), (3, 5)]
    env.close()


def test_multi_arm_plan_checks_its_waits() -> None:
    a = ReferencePlan(np.zeros((3, 3)), np.zeros(3), (GripperEvent(1, "close"),), grasp_flag=0)
    b = ReferencePlan(np.ones((4, 3)), np.zeros(4))
    plan = MultiArmPlan((a, b), (ArmWait(1, 2, 0, 1),))
    assert plan.legs(0) == [(0, 1), (1, 2)] and plan.legs(1) == [(0, 2), (2, 3)]
    assert plan.waits_at(1, 2) == (ArmWait(1, 2, 0, 1),) and plan.waits_at(0, 1) == ()
    assert plan.same_route(MultiArmPlan((a, b), (ArmWait(1, 2, 0, 1),)))
    assert not plan.same_route(MultiArmPlan((a, b), ()))
    assert not a.same_route(plan) and not plan.same_route(a)
    with pytest.raises(ValueError, match="not a leg end"):
        MultiArmPlan((a, b), (ArmWait(1, 2, 0, 0),))
    with pytest.raises(ValueError, match="never happens"):
        MultiArmPlan((a, b), (ArmWait(0, 1, 1, 3),))
    with pytest.raises(ValueError, match="beyond"):
        MultiArmPlan((a, b), (ArmWait(2, 1, 0, 1),))
    with pytest.raises(ValueError, match="waypoint 7"):
        MultiArmPlan((a, b), (ArmWait(1, 7, 0, 1),))
    with pytest.raises(ValueError, match="two or more"):
        MultiArmPlan((a,))
    with pytest.raises(ValueError, match="itself"):
        ArmWait(0, 1, 0, 1)
    with pytest.raises(ValueError, match="until"):
        ArmWait(0, 1, 1, 1, until="soon")
    with pytest.raises(ValueError, match="within"):
        ArmWait(0, 1, 1, 1, within=0.0)
    with pytest.raises(ValueError, match="index"):
        ArmWait(0, -1, 1, 1)
