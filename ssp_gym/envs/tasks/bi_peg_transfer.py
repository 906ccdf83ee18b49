"""``SSP/BiPegTransfer-v0``: ``psm1`` lifts the block off a peg on its side, hands it to
``psm2`` over the midline, and ``psm2`` places it on a peg on the other side (SurRoL's
BiPegTransfer)."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pybullet as p

from ssp_gym.envs.bimanual import BimanualPSMEnv
from ssp_gym.envs.plan import ArmWait, GripperEvent, MultiArmPlan, ReferencePlan
from ssp_gym.envs.tasks.peg_transfer import (
    BLOCK_HALF_HEIGHT,
    BLOCK_HOLE,
    BLOCK_OUTER,
    BLOCK_REST_Z,
    CARRY_Z,
    PEG_XY,
    RELEASE_DZ,
    RELEASE_WITHIN,
    SUCCESS_XY,
    SUCCESS_Z,
    build_peg_board,
)

#: The pegs of each arm's side: psm1's row (y > 0) holds the block at reset, psm2's the goal.
SOURCE_PEGS = np.flatnonzero(PEG_XY[:, 1] > 0.0)
TARGET_PEGS = np.flatnonzero(PEG_XY[:, 1] < 0.0)
#: Grasp points relative to the block's centre: the top of the wall facing each arm (psm1's
#: +y wall, psm2's -y wall), 11 mm apart, so the instruments keep their gap in the handover.
GRASP_OFFSETS = (np.array([0.0, 0.5 * (BLOCK_OUTER + BLOCK_HOLE), BLOCK_HALF_HEIGHT]),
                 np.array([0.0, -0.5 * (BLOCK_OUTER + BLOCK_HOLE), BLOCK_HALF_HEIGHT]))
#: Tool yaw across those walls (they run along x), rad: the yaw limits, one per arm.
GRASP_YAWS = (0.5 * math.pi, -0.5 * math.pi)
#: Height of the block's centre at the handover (over the midline, at the target peg's x).
HANDOVER_Z = CARRY_Z + 0.008
#: psm2 waits this far above its grasp point at the handover until the block is there, metres.
WAIT_HEIGHT = 0.015
#: The block is at the handover point within this distance (psm2 then descends), metres.
HANDOVER_WITHIN = 0.001
#: The expert's approach height over the grasp point on a peg (the single-arm expert's).
APPROACH_Z = CARRY_Z + BLOCK_HALF_HEIGHT
#: The expert closes the jaws this close to the grasp point; above this horizontal error it
#: returns to the approach point, metres.
CLOSE_DISTANCE = 0.0015
ALIGN_XY = 0.003
#: Start regions of the two tips (each arm's side, upper workspace), metres.
START1_LOW = np.array([-0.04, 0.015, 0.045])
START1_HIGH = np.array([0.04, 0.045, 0.065])
START2_LOW = np.array([-0.04, -0.045, 0.045])
START2_HIGH = np.array([0.04, -0.015, 0.065])
#: psm1 retreats to this side position and height once it has let go, metres.
RETREAT_Y = 0.03
RETREAT_Z = 0.06
#: The block counts as on psm1's side (to be picked by psm1) above this y, metres.
SOURCE_SIDE_Y = 0.009


class BiPegTransferEnv(BimanualPSMEnv):
    """Transfer the block from a peg on ``psm1``'s side to a peg on ``psm2``'s, by a handover.

    The block rests on one of the three pegs of ``psm1``'s row (``y > 0``); the goal is one of
    the three of ``psm2``'s row. Neither arm reaches the other's row (the workspace halves), so
    the block must change hands. ``psm1`` grasps the top of the block's ``+y`` wall, ``psm2``
    the ``-y`` wall (jaws across them: yaw ``+90`` and ``-90`` degrees). The desired goal is the
    block resting on the target peg with held flags ``(0, 0)``: success is the block within 5 mm
    horizontally and 4 mm vertically of it (as PegTransfer) and let go by both arms.

    Observation and goals: see :mod:`ssp_gym.envs.bimanual`; the object is the block.

    Expert: ``psm1`` approaches above its grasp point, descends, grasps, lifts the block clear
    of the peg and carries it to the handover point (block centre over the midline at the
    target peg's ``x``, ``HANDOVER_Z`` high) and holds it there; meanwhile ``psm2`` waits
    ``WAIT_HEIGHT`` above its grasp point at the handover. Once the block is there ``psm2``
    descends and closes; once it holds, ``psm1`` opens (it lets go only once the other arm
    holds) and retreats to its side; ``psm2`` carries the block over the target peg, lowers it
    and lets go. The default zone sits on the handover route: ``psm1``'s carry from the lifted
    block over its peg to the handover point.
    """

    desired_holders: ClassVar[tuple[float, float]] = (0.0, 0.0)

    def _sample_episode(self, rng: np.random.Generator) -> None:
        src = int(rng.choice(SOURCE_PEGS))
        dst = int(rng.choice(TARGET_PEGS))
        start1 = rng.uniform(START1_LOW, START1_HIGH)
        start2 = rng.uniform(START2_LOW, START2_HIGH)
        self.source_peg, self.target_peg = src, dst
        self.block_start = np.array([*PEG_XY[src], BLOCK_REST_Z])
        self.goal = np.array([*PEG_XY[dst], BLOCK_REST_Z])
        self.handover_point = np.array([self.goal[0], 0.0, HANDOVER_Z])
        self.start_positions = (start1, start2)
        self.start_yaws = GRASP_YAWS
        self.start_position = start1
        self.start_yaw = GRASP_YAWS[0]
        lift = self.block_start + GRASP_OFFSETS[0]
        self._lift_point = np.array([lift[0], lift[1], CARRY_Z + BLOCK_HALF_HEIGHT])
        self.first_target = self.handover_point + GRASP_OFFSETS[0]
        self._block_pos = self.block_start.copy()
        self._block_orn = (0.0, 0.0, 0.0, 1.0)

    def _zone_route(self) -> tuple[np.ndarray, np.ndarray]:
        """psm1's carry to the handover: its tip over the lifted block -> at the handover."""
        return self._lift_point, self.first_target

    def _release_point(self) -> np.ndarray:
        return self.goal + GRASP_OFFSETS[1] + np.array([0.0, 0.0, RELEASE_DZ])

    def _protected_points(self) -> dict[str, np.ndarray]:
        return {
            "psm1's start": self.start_positions[0],
            "psm2's start": self.start_positions[1],
            "block grasp point": self.block_start + GRASP_OFFSETS[0],
            "lift point": self._lift_point,
            "handover point": self.handover_point,
            "goal": self.goal,
        }

    def _arm_tool_poses(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        h1 = self.handover_point + GRASP_OFFSETS[0]
        h2 = self.handover_point + GRASP_OFFSETS[1]
        return (
            {"start": self.start_positions[0],
             "approach point": np.array([*(self.block_start + GRASP_OFFSETS[0])[:2], APPROACH_Z]),
             "grasp point": self.block_start + GRASP_OFFSETS[0], "lift point": self._lift_point,
             "handover grasp": h1, "retreat point": np.array([h1[0], RETREAT_Y, RETREAT_Z])},
            {"start": self.start_positions[1], "wait point": h2 + [0.0, 0.0, WAIT_HEIGHT],
             "handover grasp": h2, "release point": self._release_point()},
        )

    def _make_reference_plan(self) -> MultiArmPlan:
        """The expert's pick, handover and place as a plan. ``psm1``: ``[start, approach,
        grasp point, lift point, handover grasp, retreat]``, open from the start, close at
        the grasp point (within ``CLOSE_DISTANCE``), carry the block to the handover and open
        there once ``psm2`` is done with its grasp, then retreat. ``psm2``: ``[start, wait
        point, handover grasp, handover grasp, over the target peg, release point]``, open
        from the start; at the wait point (``WAIT_HEIGHT`` above its handover grasp) until
        ``psm1`` has reached the handover (within ``HANDOVER_WITHIN``); close at its grasp
        (within ``CLOSE_DISTANCE``), hold it (waypoint 3) until ``psm1`` is done with its
        release, carry the block over the target peg at the carry height, lower it and open at
        the release point (within ``RELEASE_WITHIN``). Each arm holds its grasp yaw
        (``GRASP_YAWS``) throughout.

        Reads only what the first observation shows: the two tips (``observation[0:3]``,
        ``observation[7:10]``), the block on its peg (``observation[14:17]``), the goal
        (``desired_goal[:3]``, the block on the target peg; the handover point is over the
        midline at its ``x``), plus the board's fixed geometry (``GRASP_OFFSETS``,
        ``CARRY_Z``, ``HANDOVER_Z``, ``RELEASE_DZ``) and ``RETREAT_Y``, ``RETREAT_Z``.
        """
        start1, start2 = self.start_positions
        grasp1 = self.block_start + GRASP_OFFSETS[0]
        approach1 = np.array([grasp1[0], grasp1[1], APPROACH_Z])
        hand1 = self.handover_point + GRASP_OFFSETS[0]
        hand2 = self.handover_point + GRASP_OFFSETS[1]
        over2 = np.array([self.goal[0] + GRASP_OFFSETS[1][0], self.goal[1] + GRASP_OFFSETS[1][1],
                          CARRY_Z + BLOCK_HALF_HEIGHT])
        held1, held2 = self.held_entries
        psm1 = ReferencePlan(
            np.stack((start1, approach1, grasp1, self._lift_point, hand1,
                      np.array([hand1[0], RETREAT_Y, RETREAT_Z]))),
            np.full(6, GRASP_YAWS[0]),
            (GripperEvent(0, "open"), GripperEvent(2, "close", CLOSE_DISTANCE),
             GripperEvent(4, "open")), grasp_flag=held1)
        psm2 = ReferencePlan(
            np.stack((start2, hand2 + [0.0, 0.0, WAIT_HEIGHT], hand2, hand2, over2,
                      self._release_point())),
            np.full(6, GRASP_YAWS[1]),
            (GripperEvent(0, "open"), GripperEvent(2, "close", CLOSE_DISTANCE),
             GripperEvent(5, "open", RELEASE_WITHIN)), grasp_flag=held2)
        return MultiArmPlan((psm1, psm2), (ArmWait(0, 4, 1, 2, "done"),
                                           ArmWait(1, 1, 0, 4, "reached", HANDOVER_WITHIN),
                                           ArmWait(1, 3, 0, 4, "done")))

    def _build_task_scene(self) -> None:
        self._block = build_peg_board(self._client, self.block_start)

    def _read_object(self) -> None:
        pos, orn = p.getBasePositionAndOrientation(self._block, physicsClientId=self._client)
        self._block_pos = np.array(pos)
        self._block_orn = orn

    def _object_pose(self) -> tuple[np.ndarray, float]:
        x, y, z, w = self._block_orn
        return self._block_pos, math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def _graspable_body(self) -> int | None:
        return self._block

    def _arm_grasp_point(self, arm: int) -> np.ndarray:
        rot = np.array(p.getMatrixFromQuaternion(self._block_orn)).reshape(3, 3)
        return self._block_pos + rot @ GRASP_OFFSETS[arm]

    def _position_reached(self, achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        """Within ``SUCCESS_XY`` horizontally and ``SUCCESS_Z`` vertically (as PegTransfer)."""
        d = achieved - desired
        return (np.linalg.norm(d[..., :2], axis=-1) < SUCCESS_XY) & (np.abs(d[..., 2]) < SUCCESS_Z)

    def _draw_markers(self) -> None:
        super()._draw_markers()
        self._visual_sphere(self.handover_point, 0.0012, (0.1, 0.4, 0.95, 0.8))

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Pick, hand over, place (see the class docstring); reads ``obs`` and the episode's
        handover point (the middle line at the goal's ``x``, ``HANDOVER_Z`` high)."""
        o = obs["observation"]
        tip1, yaw1, tip2, yaw2 = o[0:3], float(o[5]), o[7:10], float(o[12])
        block, to_grasp1, to_grasp2 = o[14:17], o[18:21], o[21:24]
        held1, held2 = o[24] > 0.5, o[25] > 0.5
        goal = obs["desired_goal"][:3]
        handover = np.array([goal[0], 0.0, HANDOVER_Z])
        turn1, turn2 = GRASP_YAWS[0] - yaw1, GRASP_YAWS[1] - yaw2
        at_handover = held1 and float(np.linalg.norm(handover - block)) < HANDOVER_WITHIN
        # psm1: pick from its side, carry to the handover, let go once psm2 holds, retreat
        if held1 and held2:
            a1 = self._move_action(np.zeros(3), turn1, 1.0)
        elif held1:
            if block[2] < CARRY_Z - 0.002 and block[1] > SOURCE_SIDE_Y:  # straight up off the peg
                delta = np.array([0.0, 0.0, CARRY_Z - block[2]])
            else:
                delta = handover - block
            a1 = self._move_action(delta, turn1, -1.0)
        elif block[1] > SOURCE_SIDE_Y and not held2:
            a1 = self._pick(tip1, to_grasp1, turn1)
        else:
            a1 = self._move_action(np.array([tip1[0], RETREAT_Y, RETREAT_Z]) - tip1, 0.0, 1.0)
        # psm2: wait over the handover, grasp there, carry to the target peg, place, let go
        if held2 and held1:
            a2 = self._move_action(np.zeros(3), turn2, -1.0)
        elif held2:
            a2 = self._place(block, goal, turn2)
        elif at_handover or (not held1 and block[1] <= SOURCE_SIDE_Y and not self._placed(
                block, goal)):
            a2 = self._pick(tip2, to_grasp2, turn2, approach_z=None if at_handover else APPROACH_Z)
        else:
            wait = handover + GRASP_OFFSETS[1] + np.array([0.0, 0.0, WAIT_HEIGHT])
            a2 = self._move_action(wait - tip2, turn2, 1.0)
        return np.concatenate((a1, a2))

    @staticmethod
    def _placed(block: np.ndarray, goal: np.ndarray) -> bool:
        return bool(np.linalg.norm(goal[:2] - block[:2]) < 0.003
                    and block[2] < BLOCK_REST_Z + 0.003)

    def _pick(self, tip: np.ndarray, to_grasp: np.ndarray, turn: float,
              approach_z: float | None = APPROACH_Z) -> np.ndarray:
        """Approach above the grasp point (at ``approach_z``; ``None``: descend straight),
        descend, close (the single-arm expert's grasp)."""
        if approach_z is not None and np.linalg.norm(to_grasp[:2]) > ALIGN_XY:
            return self._move_action(np.array([to_grasp[0], to_grasp[1], approach_z - tip[2]]),
                                     turn, 1.0)
        if np.linalg.norm(to_grasp) > CLOSE_DISTANCE:
            return self._move_action(to_grasp, turn, 1.0)
        return self._move_action(np.zeros(3), turn, -1.0)

    def _place(self, block: np.ndarray, goal: np.ndarray, turn: float) -> np.ndarray:
        """Carry the block over the goal peg at the carry height, lower it, let go (the
        single-arm expert's placing)."""
        err_xy = goal[:2] - block[:2]
        dist_xy = float(np.linalg.norm(err_xy))
        if dist_xy > 0.003:
            return self._move_action(np.array([err_xy[0], err_xy[1], CARRY_Z - block[2]]), turn,
                                     -1.0)
        dz = goal[2] + RELEASE_DZ - block[2] if dist_xy < 0.0008 else 0.0
        if dist_xy < 0.0008 and abs(dz) < 0.001:
            return self._move_action(np.zeros(3), turn, 1.0)
        return self._move_action(np.array([err_xy[0], err_xy[1], dz]), turn, -1.0)
