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
