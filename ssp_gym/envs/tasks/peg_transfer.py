"""``SSP/PegTransfer-v0``: lift a block off one peg of a peg board and place it on another."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pybullet as p

from ssp_gym.envs.behaviour import frame_arrays, pose_anchor
from ssp_gym.envs.plan import GripperEvent, ReferencePlan
from ssp_gym.envs.psm_env import PSMEnv
from ssp_gym.envs.tasks._common import MIN_ROUTE_LENGTH, sample_start

#: Peg board: top surface height and half extents, metres.
BOARD_TOP = 0.004
BOARD_HALF = (0.05, 0.035, 0.5 * BOARD_TOP)
#: Peg positions (x, y) on the board and peg half extents (square pegs), metres.
PEG_XY = np.array([[x, y] for y in (-0.018, 0.018) for x in (-0.03, 0.0, 0.03)])
PEG_HALF = (0.0015, 0.0015, 0.0075)
PEG_TOP = BOARD_TOP + 2 * PEG_HALF[2]
#: Block: a square ring (outer side 14 mm, hole 8 mm, 5 mm high), metres and kg.
BLOCK_OUTER = 0.007
BLOCK_HOLE = 0.004
BLOCK_HALF_HEIGHT = 0.0025
BLOCK_MASS = 0.003
#: Height of the block's centre when it rests on the board.
BLOCK_REST_Z = BOARD_TOP + BLOCK_HALF_HEIGHT
#: Grasp point relative to the block centre: the top of the +x wall.
GRASP_OFFSET = np.array([0.5 * (BLOCK_OUTER + BLOCK_HOLE), 0.0, BLOCK_HALF_HEIGHT])
#: Block centre height while carried (bottom 5.5 mm above the peg tops), metres.
CARRY_Z = PEG_TOP + BLOCK_HALF_HEIGHT + 0.0055
#: Tip height of the approach point above the block, metres.
APPROACH_Z = CARRY_Z + GRASP_OFFSET[2]
#: The block is released this far above its resting height, metres.
RELEASE_DZ = 0.0015
#: A follower closes the jaws within this distance of the grasp point (the expert's), metres.
CLOSE_DISTANCE = 0.0015
#: A follower opens the jaws within this distance of the release point, metres (the expert
#: lets go within 0.8 mm horizontally and 1 mm vertically).
RELEASE_WITHIN = 0.001
#: Index of the grasp point in the reference path / plan.
GRASP_WAYPOINT = 2
#: Observation entry of the grasped flag.
GRASPED_ENTRY = 13
#: Success tolerances: horizontal and vertical, metres.
SUCCESS_XY = 0.005
SUCCESS_Z = 0.004


def build_peg_board(cid: int, block_start: np.ndarray) -> int:
    """Add the peg board, its six pegs and the block (a square ring resting at ``block_start``)
    to client ``cid``; returns the block's body id."""
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=BOARD_HALF, physicsClientId=cid)
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=BOARD_HALF, rgbaColor=[0.85, 0.75, 0.55, 1], physicsClientId=cid
    )
    p.createMultiBody(0.0, col, vis, [0.0, 0.0, BOARD_HALF[2]], physicsClientId=cid)
    peg_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=PEG_HALF, physicsClientId=cid)
    peg_vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=PEG_HALF, rgbaColor=[0.3, 0.3, 0.35, 1], physicsClientId=cid
    )
    for xy in PEG_XY:
        p.createMultiBody(
            0.0, peg_col, peg_vis, [xy[0], xy[1], BOARD_TOP + PEG_HALF[2]], physicsClientId=cid
        )
    mid = 0.5 * (BLOCK_OUTER + BLOCK_HOLE)
    wall = 0.5 * (BLOCK_OUTER - BLOCK_HOLE)
    h = BLOCK_HALF_HEIGHT
    halves = [
        [BLOCK_OUTER, wall, h],
        [BLOCK_OUTER, wall, h],
        [wall, BLOCK_HOLE, h],
        [wall, BLOCK_HOLE, h],
    ]
    offsets = [[0, mid, 0], [0, -mid, 0], [mid, 0, 0], [-mid, 0, 0]]
    bcol = p.createCollisionShapeArray(
        [p.GEOM_BOX] * 4,
        halfExtents=halves,
        collisionFramePositions=offsets,
        physicsClientId=cid,
    )
    bvis = p.createVisualShapeArray(
        [p.GEOM_BOX] * 4,
        halfExtents=halves,
        visualFramePositions=offsets,
        rgbaColors=[[0.95, 0.55, 0.1, 1]] * 4,
        physicsClientId=cid,
    )
    block = p.createMultiBody(BLOCK_MASS, bcol, bvis, block_start.tolist(), physicsClientId=cid)
    p.changeDynamics(block, -1, lateralFriction=0.6, physicsClientId=cid)
    return block


class PegTransferEnv(PSMEnv):
    """Move a block (a square ring) from one peg of a six-peg board to another.

    Observation: ``[x, y, z, roll, pitch, yaw, jaw]`` then the block position (3), the block's
    grasp point relative to the tip (3) and a grasped flag (1). Achieved goal: the block centre;
    desired goal: the block centre resting on the target peg. Success: within 5 mm horizontally
    and 4 mm vertically (so a block stuck on top of a peg fails).

    Expert: approach above the grasp point (top of one wall), descend, grasp, lift the block
    clear of the pegs, carry it over the target peg, align, lower it and let go. The default zone
    sits on the first leg, start -> approach point.
    """

    task_obs_dim: ClassVar[int] = 7
    has_grasp: ClassVar[bool] = True
    behaviour_phases: ClassVar[tuple[str, ...]] = ("grasp", "carry")

    def _sample_episode(self, rng: np.random.Generator) -> None:
        while True:
            src, dst = rng.choice(len(PEG_XY), size=2, replace=False)
            start = sample_start(rng)
            block = np.array([*PEG_XY[src], BLOCK_REST_Z])
            approach = np.array([*(block + GRASP_OFFSET)[:2], APPROACH_Z])
            if np.linalg.norm(approach - start) >= MIN_ROUTE_LENGTH:
                break
        self.source_peg, self.target_peg = int(src), int(dst)
        self.block_start = block
        self.start_position = start
        self.start_yaw = 0.0
        self.goal = np.array([*PEG_XY[dst], BLOCK_REST_Z])
        self.first_target = approach
        self._block_pos = block.copy()
        self._block_orn = (0.0, 0.0, 0.0, 1.0)

    def _protected_points(self) -> dict[str, np.ndarray]:
        return {
            "start": self.start_position,
            "approach point": self.first_target,
            "block grasp point": self.block_start + GRASP_OFFSET,
            "goal": self.goal,
        }

    def _tool_poses(self) -> dict[str, np.ndarray]:
        return {
            "start": self.start_position,
            "approach point": self.first_target,
            "block grasp point": self.block_start + GRASP_OFFSET,
            "release point": self.goal + GRASP_OFFSET + np.array([0.0, 0.0, RELEASE_DZ]),
        }

    def _build_task_scene(self) -> None:
        self._block = build_peg_board(self._client, self.block_start)

    def _after_step(self) -> None:
        pos, orn = p.getBasePositionAndOrientation(self._block, physicsClientId=self._client)
        self._block_pos = np.array(pos)
        self._block_orn = orn

    def _block_grasp_point(self) -> np.ndarray:
        rot = np.array(p.getMatrixFromQuaternion(self._block_orn)).reshape(3, 3)
        return self._block_pos + rot @ GRASP_OFFSET

    def _graspable_body(self) -> int | None:
        return self._block

    def _grasp_point(self) -> np.ndarray | None:
        return self._block_grasp_point()

    def _task_obs(self) -> np.ndarray:
        return np.concatenate(
            (self._block_pos, self._block_grasp_point() - self._tip, (float(self.grasped),))
        )

    def _achieved_goal(self) -> np.ndarray:
        return self._block_pos.copy()

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        """Sparse reward, vectorised: ``0`` within 5 mm in x-y and 4 mm in z, else ``-1``."""
        d = np.asarray(achieved_goal) - np.asarray(desired_goal)
        ok = (np.linalg.norm(d[..., :2], axis=-1) < SUCCESS_XY) & (np.abs(d[..., 2]) < SUCCESS_Z)
        return ok.astype(np.float64) - 1.0

    def _extra_info(self) -> dict[str, Any]:
        return {"grasped": self.grasped}

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Approach, grasp, lift, carry, align, lower, release (see the class docstring)."""
        o = obs["observation"]
        tip = o[0:3]
        yaw = float(o[5])
        block = o[7:10]
        to_grasp = o[10:13]
        grasped = o[13] > 0.5
        goal = obs["desired_goal"]
        err_xy = goal[:2] - block[:2]
        dist_xy = float(np.linalg.norm(err_xy))
        yaw_error = -yaw
        if grasped:
            if dist_xy > 0.003:
                if block[2] < CARRY_Z - 0.002:  # lift straight up, clear of the peg
                    delta = np.array([0.0, 0.0, CARRY_Z - block[2]])
                else:
                    delta = np.array([err_xy[0], err_xy[1], CARRY_Z - block[2]])
                return self._move_action(delta, yaw_error, -1.0)
            release_z = goal[2] + RELEASE_DZ
            dz = release_z - block[2] if dist_xy < 0.0008 else 0.0
            if dist_xy < 0.0008 and abs(dz) < 0.001:
                return self._move_action(np.zeros(3), yaw_error, 1.0)  # let go
            return self._move_action(np.array([err_xy[0], err_xy[1], dz]), yaw_error, -1.0)
        if dist_xy < 0.003 and block[2] < BLOCK_REST_Z + 0.003:
            return self._move_action(np.zeros(3), yaw_error, 1.0)  # placed: stay, jaws open
        if np.linalg.norm(to_grasp[:2]) > 0.003:
            approach = np.array([to_grasp[0], to_grasp[1], APPROACH_Z - tip[2]])
            return self._move_action(approach, yaw_error, 1.0)
        if np.linalg.norm(to_grasp) > 0.0015:
            return self._move_action(to_grasp, yaw_error, 1.0)
        return self._move_action(np.zeros(3), yaw_error, -1.0)

    def behaviour_frame(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Phase ``"grasp"`` (the block not held: approach, descend, close; and after the
        release) anchored at the block's grasp point (``observation[0:3] +
        observation[10:13]``); phase ``"carry"`` (held, ``observation[13]``: lift, carry, lower)
        anchored at the block's place on the target peg (``desired_goal``). Orientation is
        measured absolutely in both (the expert holds the yaw at 0). Batches work."""
        o, goal = frame_arrays(obs)
        held = o[..., GRASPED_ENTRY] > 0.5
        anchor = np.where(held[..., None], pose_anchor(goal),
                          pose_anchor(o[..., 0:3] + o[..., 10:13]))
        return anchor, held.astype(np.int64)

    def reference_path(self) -> np.ndarray:
        """The expert's tip route: start, approach, grasp, lift, over the target, release."""
        grasp = self.block_start + GRASP_OFFSET
        lift = np.array([grasp[0], grasp[1], CARRY_Z + GRASP_OFFSET[2]])
        over = np.array([self.goal[0] + GRASP_OFFSET[0], self.goal[1], lift[2]])
        release = self.goal + GRASP_OFFSET + np.array([0.0, 0.0, RELEASE_DZ])
        return np.stack((self.start_position, self.first_target, grasp, lift, over, release))

    def _make_reference_plan(self) -> ReferencePlan:
        """The expert's tip route with its gripper events: open at the start, close at the
        block's grasp point (waypoint 2, within ``CLOSE_DISTANCE``), open at the release point
        (the last waypoint, within ``RELEASE_WITHIN``); yaw 0 throughout, as the expert's.

        Reads only what the first observation shows: the tool start (``observation[0:3]``),
        the block's grasp point at reset (``observation[0:3] + observation[10:13]``) and the
        goal (``desired_goal``, the block centre on the target peg), plus the board's fixed
        geometry (``GRASP_OFFSET``, ``CARRY_Z``, ``RELEASE_DZ``).
        """
        path = self.reference_path()
        events = (GripperEvent(0, "open"),
                  GripperEvent(GRASP_WAYPOINT, "close", CLOSE_DISTANCE),
                  GripperEvent(len(path) - 1, "open", RELEASE_WITHIN))
        return ReferencePlan(path, np.zeros(len(path)), events, grasp_flag=GRASPED_ENTRY)
