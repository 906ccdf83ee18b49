"""``SSP/NeedlePick-v0`` and ``SSP/GauzeRetrieve-v0``: grasp an object on the tray and carry it
to a goal point in the air."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pybullet as p

from ssp_gym.envs.behaviour import frame_arrays, pose_anchor
from ssp_gym.envs.plan import GripperEvent, ReferencePlan
from ssp_gym.envs.psm_env import PSMEnv
from ssp_gym.envs.tasks._common import (
    AIR_GOAL_HIGH,
    AIR_GOAL_LOW,
    MIN_ROUTE_LENGTH,
    create_box,
    fold_half_turn,
    sample_object_xy_yaw,
    sample_start,
)

#: The expert approaches the object from this height above its grasp point, metres.
APPROACH_HEIGHT = 0.015
#: The expert closes the jaws when the tip is this close to the grasp point, metres.
CLOSE_DISTANCE = 0.0015
#: Horizontal error above which the expert returns to the approach point, metres.
ALIGN_XY = 0.003
#: Index of the grasp point in the reference path / plan.
GRASP_WAYPOINT = 2
#: Observation entry of the grasped flag.
GRASPED_ENTRY = 14


class PickAndPlaceEnv(PSMEnv):
    """Shared logic of the grasp-and-carry tasks.

    Observation: ``[x, y, z, roll, pitch, yaw, jaw]`` then the object position (3), the object
    relative to the tip (3), the object yaw (1) and a grasped flag (1). Achieved goal: the object
    position. Success: the object within 5 mm of the goal.

    Expert: straight to the approach point above the object with open jaws, straight down to the
    grasp point, close, then carry the object straight to the goal and hold it there. Its route
    (``reference_path``) is ``start -> approach -> grasp point -> goal``; the default zone sits on
    the first leg.
    """

    task_obs_dim: ClassVar[int] = 8
    has_grasp: ClassVar[bool] = True
    behaviour_phases: ClassVar[tuple[str, ...]] = ("grasp", "carry")
    #: Half extents of the object box, metres; its mass, kg; its colour.
    object_half_extents: ClassVar[tuple[float, float, float]] = (0.01, 0.0008, 0.0008)
    object_mass: ClassVar[float] = 0.001
    object_rgba: ClassVar[tuple[float, float, float, float]] = (0.8, 0.8, 0.85, 1.0)
    #: Whether the object's yaw is random (a gauze square is laid flat with yaw 0).
    random_object_yaw: ClassVar[bool] = True

    def _sample_episode(self, rng: np.random.Generator) -> None:
        while True:
            xy, yaw = sample_object_xy_yaw(rng)
            start = sample_start(rng)
            goal = rng.uniform(AIR_GOAL_LOW, AIR_GOAL_HIGH)
            obj = np.array([xy[0], xy[1], self.object_half_extents[2]])
            approach = obj + np.array([0.0, 0.0, APPROACH_HEIGHT])
            if (
                np.linalg.norm(approach - start) >= MIN_ROUTE_LENGTH
                and np.linalg.norm(goal - obj) >= 0.02
            ):
                break
        self.object_start = obj
        self.object_yaw = yaw if self.random_object_yaw else 0.0
        self.start_position = start
        self.start_yaw = 0.0
        self.goal = goal
        self.first_target = approach
        self._object_pos = obj.copy()
        self._object_yaw_now = self.object_yaw

    def _protected_points(self) -> dict[str, np.ndarray]:
        return {
            "start": self.start_position,
            "approach point": self.first_target,
            "object": self.object_start,
            "goal": self.goal,
        }

    def _tool_poses(self) -> dict[str, np.ndarray]:
        return {
            "start": self.start_position,
            "approach point": self.first_target,
            "object": self.object_start,
            "goal": self.goal,
        }

    def _build_task_scene(self) -> None:
        self._object = create_box(
            self._client,
            self.object_half_extents,
            self.object_start,
            self.object_yaw,
            self.object_mass,
            self.object_rgba,
        )

    def _read_object(self) -> None:
        pos, orn = p.getBasePositionAndOrientation(self._object, physicsClientId=self._client)
        self._object_pos = np.array(pos)
        x, y, z, w = orn
        self._object_yaw_now = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def _after_step(self) -> None:
        self._read_object()

    def _graspable_body(self) -> int | None:
        return self._object

    def _grasp_point(self) -> np.ndarray | None:
        return self._object_pos

    def _task_obs(self) -> np.ndarray:
        return np.concatenate(
            (
                self._object_pos,
                self._object_pos - self._tip,
                (self._object_yaw_now, 1.0 if self.grasped else 0.0),
            )
        )

    def _achieved_goal(self) -> np.ndarray:
        return self._object_pos.copy()

    def _extra_info(self) -> dict[str, object]:
        return {"grasped": self.grasped}

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Approach, descend, grasp, carry (see the class docstring)."""
        o = obs["observation"]
        tip, yaw = o[0:3], float(o[5])
        obj, obj_yaw, grasped = o[7:10], float(o[13]), o[14] > 0.5
        yaw_error = fold_half_turn(obj_yaw) - yaw
        if grasped:
            return self._move_action(obs["desired_goal"] - obs["achieved_goal"], 0.0, -1.0)
        to_obj = obj - tip
        if np.linalg.norm(to_obj[:2]) > ALIGN_XY:
            approach = obj + np.array([0.0, 0.0, APPROACH_HEIGHT])
            return self._move_action(approach - tip, yaw_error, 1.0)
        if np.linalg.norm(to_obj) > CLOSE_DISTANCE:
            return self._move_action(to_obj, yaw_error, 1.0)
        return self._move_action(np.zeros(3), yaw_error, -1.0)

    def behaviour_frame(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Phase ``"grasp"`` (the object not held: approach, descend, close) anchored at the
        object (``observation[7:10]``) with its folded yaw (``observation[13]``, the yaw the
        expert turns the jaws to); phase ``"carry"`` (held, ``observation[14]``) anchored at the
        goal (``desired_goal``) with the tool's own yaw (``observation[5]``): the yaw is not
        measured while carrying (a goal point has no orientation, and the held object turns
        with the tool, so it is no anchor). Batches work."""
        o, goal = frame_arrays(obs)
        held = o[..., GRASPED_ENTRY] > 0.5
        obj_yaw = np.mod(o[..., 13] + 0.5 * math.pi, math.pi) - 0.5 * math.pi
        anchor = np.where(held[..., None], pose_anchor(goal, o[..., 5]),
                          pose_anchor(o[..., 7:10], obj_yaw))
        return anchor, held.astype(np.int64)

    def reference_path(self) -> np.ndarray:
        """The expert's route: ``[start, approach, grasp point, goal]``."""
        return np.stack((self.start_position, self.first_target, self.object_start, self.goal))

    def _make_reference_plan(self) -> ReferencePlan:
        """The expert's route with its gripper events: open at the start, close at the grasp
        point (waypoint 2, within ``CLOSE_DISTANCE``), carry to the goal; the yaw target is the
        object's folded yaw throughout (the expert turns to it before the grasp and keeps it).

        Reads only what the first observation shows: the tool start (``observation[0:3]``),
        the object's position and yaw at reset (``observation[7:10]``, ``observation[13]``) and
        the goal (``desired_goal``), plus the task's fixed ``APPROACH_HEIGHT``.
        """
        yaw = fold_half_turn(self.object_yaw)
        events = (GripperEvent(0, "open"), GripperEvent(GRASP_WAYPOINT, "close", CLOSE_DISTANCE))
        return ReferencePlan(self.reference_path(), np.full(4, yaw), events,
                             grasp_flag=GRASPED_ENTRY)


class NeedlePickEnv(PickAndPlaceEnv):
    """Grasp a needle (a thin bar, 2 cm long) lying on the tray and carry it to a goal point in
    the air. See :class:`PickAndPlaceEnv` for observation, success and expert."""


class GauzeRetrieveEnv(PickAndPlaceEnv):
    """Grasp a square of gauze (2.4 cm, 1 mm thick) lying flat on the tray and carry it to a goal
    point in the air. See :class:`PickAndPlaceEnv` for observation, success and expert."""

    object_half_extents: ClassVar[tuple[float, float, float]] = (0.012, 0.012, 0.0005)
    object_mass: ClassVar[float] = 0.002
    object_rgba: ClassVar[tuple[float, float, float, float]] = (0.95, 0.95, 0.92, 1.0)
    random_object_yaw: ClassVar[bool] = False
