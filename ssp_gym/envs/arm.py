"""One PSM in a PyBullet client: its servo targets, its measured state, its tool points and its
grasp.

:class:`PSMArm` is the per-arm part of every SSP env: the single-arm tasks hold one
(:attr:`ssp_gym.envs.psm_env.PSMEnv.arm`), the bimanual tasks two
(:mod:`ssp_gym.envs.bimanual`). It owns the arm's body id, its kinematics (placed at its remote
centre of motion), the joint servo gain, the measured joint values and the held object; it
makes the PyBullet calls that concern the arm alone. The env decides *when* to call them (the
control step, the substeps, the grasp rules) and which object is graspable.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p

from ssp_gym.envs import kinematics as kin
from ssp_gym.envs import scene
from ssp_gym.envs.tool import tool_points_from_frames

__all__ = ["N_ARM_JOINTS", "WRIST_LINK_INDEX", "YAW_LIMIT", "PSMArm"]

#: Yaw targets are clipped to +-YAW_LIMIT, rad.
YAW_LIMIT = math.radians(90.0)
#: Number of arm joints (the two jaws follow).
N_ARM_JOINTS = 6
#: PyBullet link index of DH frame 6 (the wrist-yaw link, which holds grasped objects).
WRIST_LINK_INDEX = 5
#: PyBullet link indices of DH frames 5 and 6, whose frames give the checked tool points.
TOOL_LINKS = (4, 5)


class PSMArm:
    """One PSM: body, kinematics, servo, measured state and grasp.

    Args:
        rcm: world position of the arm's remote centre of motion, metres.
        name: the arm's name (``"psm1"``, ``"psm2"``).

    Attributes:
        name: the arm's name.
        kinematics: the arm's :class:`~ssp_gym.envs.kinematics.PSMKinematics`.
        robot: PyBullet body id (``-1`` until :meth:`place`).
        q: ``(8,)`` measured joint values (six arm joints, two jaws).
        tip: ``(3,)`` measured tool-tip position (world, metres).
        rpy: ``(3,)`` measured task-space ``[roll, pitch, yaw]``.
        jaw: measured jaw opening, rad.
        jaw_target: the jaw opening the servo is driving to, rad.
        held_body: body id of the held object, or ``None``.
        held_pose: the held object's pose in the wrist-yaw link frame ``(position, quaternion)``.
    """

    def __init__(self, rcm: np.ndarray, name: str = "psm1") -> None:
        self.name = name
        self.kinematics = kin.PSMKinematics(rcm=rcm)
        self.client = -1
        self.robot = -1
        self.position_gain = 1.0
        self.jaw_target = 0.0
        self.q = np.zeros(N_ARM_JOINTS + 2)
        self.tip = np.zeros(3)
        self.rpy = np.zeros(3)
        self.jaw = 0.0
        self.held_body: int | None = None
        self.held_pose: tuple[Any, Any] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))

    @property
    def rcm(self) -> np.ndarray:
        """World position of the remote centre of motion, metres."""
        return self.kinematics.rcm

    def place(self, client: int, robot: int, q: np.ndarray, jaw: float,
              position_gain: float) -> None:
        """Take body ``robot`` of ``client``, set it at rest at joints ``q`` with jaw opening
        ``jaw`` (rad) holding nothing, and servo it there with ``position_gain`` (the share of
        the error the motors remove per physics step)."""
        self.client = client
        self.robot = robot
        self.held_body = None
        self.jaw_target = float(jaw)
        scene.place_arm(client, robot, q, jaw)
        self.position_gain = float(position_gain)
        self.command(q, jaw)

    def command(self, q_target: np.ndarray, jaw: float) -> None:
        """Servo the joints to ``q_target`` (6,) and the jaws to ``jaw`` (rad)."""
        scene.command_arm(self.client, self.robot, q_target, jaw, self.position_gain)

    def servo_target(self, move: np.ndarray, yaw_step: float, low: np.ndarray,
                     high: np.ndarray) -> np.ndarray:
        """Joint targets ``(6,)`` for the tip moved by ``move`` metres from its measured
        position (clipped to the box ``low .. high``) and the yaw turned by ``yaw_step`` rad
        (clipped to ``+-YAW_LIMIT``), roll and pitch zero."""
        target = np.clip(self.tip + move, low, high)
        target_yaw = float(np.clip(self.rpy[2] + yaw_step, -YAW_LIMIT, YAW_LIMIT))
        return self.kinematics.ik(target, target_yaw, q4_hint=float(self.q[3]))

    def read_state(self) -> None:
        """Read the joints and update :attr:`q`, :attr:`tip`, :attr:`rpy` and :attr:`jaw`."""
        states = p.getJointStates(self.robot, range(N_ARM_JOINTS + 2), physicsClientId=self.client)
        self.q = np.array([s[0] for s in states])
        self.tip, self.rpy = self.kinematics.fk(self.q[:N_ARM_JOINTS])
        self.jaw = float(self.q[6] - self.q[7])

    def link_frames(self) -> tuple[tuple[float, ...], Any]:
        """The raw frames the tool points come from, now: ``(row, wrist)`` with ``row`` the
        origins of DH links 5 and 6 and link 6's quaternion (10 numbers, the input of
        :func:`~ssp_gym.envs.tool.tool_points_from_frames`) and ``wrist`` link 6's PyBullet
        link state (for :meth:`carry`)."""
        s5, s6 = p.getLinkStates(self.robot, TOOL_LINKS, computeForwardKinematics=True,
                                 physicsClientId=self.client)
        return (*s5[4], *s6[4], *s6[5]), s6

    def tool_points(self) -> np.ndarray:
        """The 5 checked tool points ``(5, 3)`` now (wrist-pitch point, wrist-yaw point, tip,
        midpoint pitch-yaw, midpoint yaw-tip)."""
        return tool_points_from_frames(np.array([self.link_frames()[0]]))[0]

    def grasp(self, body: int) -> None:
        """Hold ``body``: record its pose in the wrist-yaw link frame (a rigid attachment,
        see :meth:`carry`)."""
        cid = self.client
        link = p.getLinkState(self.robot, WRIST_LINK_INDEX, computeForwardKinematics=True,
                              physicsClientId=cid)
        obj_pos, obj_orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        inv_pos, inv_orn = p.invertTransform(link[4], link[5])
        self.held_pose = p.multiplyTransforms(inv_pos, inv_orn, obj_pos, obj_orn)
        self.held_body = body

    def release(self, drop: bool = True) -> None:
        """Let go of the held object; with ``drop`` it starts at rest (gravity takes it),
        without it its state is left as it is (another arm holds it)."""
        if drop and self.held_body is not None:
            p.resetBaseVelocity(self.held_body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                                physicsClientId=self.client)
        self.held_body = None

    def carry(self, link: Any = None) -> None:
        """Put the held object at its grasp pose in the wrist frame (after each substep);
        ``link``: the wrist link's state of this substep when already read.

        Grasping is a rigid kinematic attachment rather than a PyBullet constraint: a fixed
        constraint between the light wrist link and a small object is soft (it let a block on a
        lever arm of 6 mm swing by 0.2 rad), which made the carried object's pose depend on
        solver details.
        """
        cid = self.client
        if link is None:
            link = p.getLinkState(self.robot, WRIST_LINK_INDEX, computeForwardKinematics=True,
                                  physicsClientId=cid)
        pos, orn = p.multiplyTransforms(link[4], link[5], *self.held_pose)
        p.resetBasePositionAndOrientation(self.held_body, pos, orn, physicsClientId=cid)
        p.resetBaseVelocity(self.held_body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)
