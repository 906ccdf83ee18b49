"""``SSP/NeedleRegrasp-v0``: ``psm1`` holds a needle in the air, ``psm2`` regrasps it (a
handover) and carries it to a goal on its side (SurRoL's NeedleRegrasp)."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pybullet as p

from ssp_gym.envs import kinematics as kin
from ssp_gym.envs.bimanual import BimanualPSMEnv
from ssp_gym.envs.plan import ArmWait, GripperEvent, MultiArmPlan, ReferencePlan
from ssp_gym.envs.tasks._common import (
    MIN_ROUTE_LENGTH,
    create_box,
    fold_half_turn,
    yaw_quaternion,
)

#: The needle: a thin bar 3 cm long (longer than NeedlePick's, for two grasps), metres and kg.
NEEDLE_HALF_EXTENTS = (0.015, 0.0008, 0.0008)
NEEDLE_MASS = 0.001
#: The two grasp points lie this far from the needle's centre along it (7 mm from each end).
GRASP_ALONG = 0.008
#: Needle centre at reset (held by psm1 in the air, over the midline), metres.
NEEDLE_LOW = np.array([-0.015, -0.004, 0.03])
NEEDLE_HIGH = np.array([0.015, 0.004, 0.045])
#: Needle yaw at reset: within this of the x axis, so that the two grasp points face the arms'
#: sides and the tool yaw stays inside its limits, rad.
NEEDLE_YAW_RANGE = math.pi / 4
#: psm2's start region (its side, upper workspace), metres.
START2_LOW = np.array([-0.04, -0.045, 0.045])
START2_HIGH = np.array([0.04, -0.025, 0.065])
#: Goal of the needle's centre (psm2's side, in the air), metres.
GOAL_LOW = np.array([-0.03, -0.03, 0.03])
GOAL_HIGH = np.array([0.03, -0.015, 0.055])
#: The needle is carried at least this far, metres.
MIN_CARRY = 0.02
#: psm2 approaches its grasp point from this high above it, metres.
APPROACH_HEIGHT = 0.015
#: The expert closes psm2's jaws this close to the grasp point; above this horizontal error it
#: goes back to the approach point, metres.
CLOSE_DISTANCE = 0.0015
ALIGN_XY = 0.003
#: psm1 retreats to this side position and height once it has let go, metres.
RETREAT_Y = 0.03
RETREAT_Z = 0.06


class NeedleRegraspEnv(BimanualPSMEnv):
    """Hand a needle over from ``psm1`` to ``psm2`` and bring it to a goal.

    At reset ``psm1`` holds a 3 cm needle in the air over the midline at one grasp point
    (``GRASP_ALONG`` from the centre, on its own side); ``psm2`` starts on its side with open
    jaws. ``psm2``'s grasp point is the needle's other half (``GRASP_ALONG`` the other way). The
    desired goal is the needle's centre at a point on ``psm2``'s side with held flags ``(0, 1)``:
    success is the needle within ``distance_threshold`` (5 mm) of the goal, held by ``psm2``
    alone. (A policy may also drop the needle and pick it up from the tray with ``psm2``.)

    Observation and goals: see :mod:`ssp_gym.envs.bimanual`; the object is the needle (its
    yaw is its bar's heading).

    Expert: ``psm1`` holds still with closed jaws until ``psm2`` holds the needle, then opens
    (the handover: it lets go only once the other arm holds) and retreats to its side
    (``RETREAT_Y``, ``RETREAT_Z``). ``psm2`` goes straight to the approach point
    ``APPROACH_HEIGHT`` above its grasp point turning its jaws across the needle, descends,
    closes, waits for ``psm1`` to let go, then carries the needle straight to the goal. The
    default zone sits on ``psm2``'s route to the handover, start -> approach point.
    """

    desired_holders: ClassVar[tuple[float, float]] = (0.0, 1.0)

    def _sample_episode(self, rng: np.random.Generator) -> None:
        while True:
            centre = rng.uniform(NEEDLE_LOW, NEEDLE_HIGH)
            yaw = float(rng.uniform(-NEEDLE_YAW_RANGE, NEEDLE_YAW_RANGE))
            # psm1 holds the end on its side (+y); at yaw 0 the +x end
            end = 1.0 if yaw >= 0.0 else -1.0
            along = end * GRASP_ALONG * np.array([math.cos(yaw), math.sin(yaw), 0.0])
            start2 = rng.uniform(START2_LOW, START2_HIGH)
            approach = centre - along + np.array([0.0, 0.0, APPROACH_HEIGHT])
            goal = rng.uniform(GOAL_LOW, GOAL_HIGH)
            if (np.linalg.norm(approach - start2) >= MIN_ROUTE_LENGTH
                    and np.linalg.norm(goal - centre) >= MIN_CARRY):
                break
        self.needle_start = centre
        self.needle_yaw = yaw
        self._end = end
        hold = centre + along
        self.start_positions = (hold, start2)
        self.start_yaws = (fold_half_turn(yaw), 0.0)
        self.start_position = start2  # the default zone's route: psm2's, start -> approach
        self.start_yaw = 0.0
        self.first_target = approach
        self.goal = goal
        self._needle_pos = centre.copy()
        self._needle_orn = tuple(yaw_quaternion(yaw))

    def _needle_offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """The grasp points of psm1 and psm2 relative to the needle's centre, now."""
        rot = np.array(p.getMatrixFromQuaternion(self._needle_orn)).reshape(3, 3)
        along = self._end * GRASP_ALONG * rot[:, 0]
        return along, -along

    def _protected_points(self) -> dict[str, np.ndarray]:
        along = self.start_positions[0] - self.needle_start
        return {
            "needle": self.needle_start,
            "psm1's grasp point": self.start_positions[0],
            "psm2's grasp point": self.needle_start - along,
            "psm2's start": self.start_positions[1],
            "approach point": self.first_target,
            "goal": self.goal,
        }

    def _retreat_point(self) -> np.ndarray:
        hold = self.start_positions[0]
        return np.array([hold[0], RETREAT_Y, RETREAT_Z])

    def _arm_tool_poses(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        along = self.start_positions[0] - self.needle_start
        return ({"grasp point": self.start_positions[0], "retreat point": self._retreat_point()},
                {"start": self.start_positions[1], "approach point": self.first_target,
                 "grasp point": self.needle_start - along, "goal pose": self.goal - along})

    def _start_jaws(self) -> tuple[float, float]:
        return kin.JAW_LOWER, kin.JAW_UPPER

    def _make_reference_plan(self) -> MultiArmPlan:
        """The expert's handover as a plan. ``psm1``: ``[hold, hold, retreat]``, jaws closed
        from the start, open at waypoint 1 once ``psm2`` is done with its grasp (holds the
        needle), then the retreat. ``psm2``: ``[start, approach, grasp point, grasp point,
        carried]``, open from the start, close at the grasp point (within
        ``CLOSE_DISTANCE``), hold it (waypoint 3) until ``psm1`` is done with its release, then
        carry the needle so that its centre reaches the goal (the grasp point moved by
        ``goal - needle centre``). Both arms hold the needle's folded yaw throughout.

        Reads only what the first observation shows: ``psm1``'s tip (``observation[0:3]``, its
        grasp point), ``psm2``'s tip (``observation[7:10]``), the needle's centre and yaw
        (``observation[14:18]``; ``psm2``'s grasp point is the centre mirrored from
        ``psm1``'s), the goal (``desired_goal[:3]``), plus ``APPROACH_HEIGHT``, ``RETREAT_Y``
        and ``RETREAT_Z``.
        """
        hold, start2 = self.start_positions
        grasp2 = 2.0 * self.needle_start - hold
        carried = grasp2 + (self.goal - self.needle_start)
        yaw = fold_half_turn(self.needle_yaw)
        held1, held2 = self.held_entries
        psm1 = ReferencePlan(np.stack((hold, hold, self._retreat_point())), np.full(3, yaw),
                             (GripperEvent(0, "close"), GripperEvent(1, "open")),
                             grasp_flag=held1)
        psm2 = ReferencePlan(np.stack((start2, self.first_target, grasp2, grasp2, carried)),
                             np.full(5, yaw),
                             (GripperEvent(0, "open"), GripperEvent(2, "close", CLOSE_DISTANCE)),
                             grasp_flag=held2)
        return MultiArmPlan((psm1, psm2), (ArmWait(0, 1, 1, 2, "done"),
                                           ArmWait(1, 3, 0, 1, "done")))

    def _build_task_scene(self) -> None:
        self._needle = create_box(self._client, NEEDLE_HALF_EXTENTS, self.needle_start,
                                  self.needle_yaw, NEEDLE_MASS, (0.8, 0.8, 0.85, 1.0))

    def _after_build(self) -> None:
        self._hold_at_start(0)

    def _read_object(self) -> None:
        pos, orn = p.getBasePositionAndOrientation(self._needle, physicsClientId=self._client)
        self._needle_pos = np.array(pos)
        self._needle_orn = orn

    def _object_pose(self) -> tuple[np.ndarray, float]:
        x, y, z, w = self._needle_orn
        return self._needle_pos, math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def _graspable_body(self) -> int | None:
        return self._needle

    def _arm_grasp_point(self, arm: int) -> np.ndarray:
        return self._needle_pos + self._needle_offsets()[arm]

    def _draw_markers(self) -> None:
        super()._draw_markers()
        self._visual_sphere(self.first_target, 0.0012, (0.1, 0.4, 0.95, 0.8))

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The handover (see the class docstring); reads only ``obs``."""
        o = obs["observation"]
        tip1, yaw1, yaw2 = o[0:3], float(o[5]), float(o[12])
        needle, needle_yaw = o[14:17], float(o[17])
        to_grasp2 = o[21:24]
        held1, held2 = o[24] > 0.5, o[25] > 0.5
        yaw_target = fold_half_turn(needle_yaw)
        # psm1: hold until psm2 holds, then let go, then retreat
        if held1 and not held2:
            a1 = self._move_action(np.zeros(3), yaw_target - yaw1, -1.0)
        elif held1:
            a1 = self._move_action(np.zeros(3), 0.0, 1.0)
        else:
            retreat = np.array([tip1[0], RETREAT_Y, RETREAT_Z])
            a1 = self._move_action(retreat - tip1, 0.0, 1.0)
        # psm2: approach, descend, close; wait for the release; carry
        if held2:
            delta = np.zeros(3) if held1 else obs["desired_goal"][:3] - needle
            a2 = self._move_action(delta, yaw_target - yaw2, -1.0)
        elif np.linalg.norm(to_grasp2[:2]) > ALIGN_XY:
            approach = to_grasp2 + np.array([0.0, 0.0, APPROACH_HEIGHT])
            a2 = self._move_action(approach, yaw_target - yaw2, 1.0)
        elif np.linalg.norm(to_grasp2) > CLOSE_DISTANCE:
            a2 = self._move_action(to_grasp2, yaw_target - yaw2, 1.0)
        else:
            a2 = self._move_action(np.zeros(3), yaw_target - yaw2, -1.0)
        return np.concatenate((a1, a2))
