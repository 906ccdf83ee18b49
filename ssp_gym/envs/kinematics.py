"""Kinematics of the da Vinci Patient Side Manipulator (PSM), in numpy.

The PSM is described with the modified (Craig) Denavit-Hartenberg convention used by the dVRK:
the transform from frame ``i-1`` to frame ``i`` is ``Rx(alpha) Tx(a) Rz(theta) Tz(d)`` with

=====  ======  =====  =========  =========  ==========================
joint  a (m)   alpha  d (m)      theta      type, limits
=====  ======  =====  =========  =========  ==========================
1      0       pi/2   0          q1 + pi/2  R, +-91 deg (outer yaw)
2      0       -pi/2  0          q2 - pi/2  R, +-53 deg (outer pitch)
3      0       pi/2   q3-0.4318  0          P, 0 .. 0.24 m (insertion)
4      0       0      0.4162     q4         R, +-260 deg (shaft roll)
5      0       -pi/2  0          q5 - pi/2  R, +-80 deg (wrist pitch)
6      0.0091  -pi/2  0          q6 - pi/2  R, +-80 deg (wrist yaw)
=====  ======  =====  =========  =========  ==========================

The tool tip is ``0.0102`` m past the wrist-yaw axis, along the jaws (the dVRK tool-tip transform:
a fixed rotation and a translation of ``0.0102`` m). Frames 1 and 2 share their origin: the
remote centre of motion (RCM), which is the origin of the base frame and never moves. The base
frame has z up; at ``q = 0`` the shaft points straight down (``-z``) and the wrist is straight.

Everything here works in the *base* (RCM) frame. :class:`PSMKinematics` adds the world placement.

Orientation convention of the task space: the *reference* tool orientation ``R_DOWN`` is the tip
orientation at ``q = 0`` (jaws pointing straight down). A tool orientation ``R`` is reported as
the extrinsic roll-pitch-yaw angles of ``R @ R_DOWN.T`` (world-frame rotation away from the
reference), so the tool held pointing down with yaw ``psi`` about the vertical reads
``(0, 0, psi)``. The inverse kinematics keeps roll and pitch at zero and sets the yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Modified-DH parameters of the PSM (dVRK).
DH_A = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0091])
DH_ALPHA = np.array([math.pi / 2, -math.pi / 2, math.pi / 2, 0.0, -math.pi / 2, -math.pi / 2])
DH_D = np.array([0.0, 0.0, -0.4318, 0.4162, 0.0, 0.0])
DH_THETA = np.array([math.pi / 2, -math.pi / 2, 0.0, 0.0, -math.pi / 2, -math.pi / 2])
#: Index of the prismatic (insertion) joint.
PRISMATIC_JOINT = 2
#: Distance from the wrist-yaw axis to the tool tip, metres.
TOOL_TIP_OFFSET = 0.0102
#: Distance from the wrist-pitch axis to the wrist-yaw axis, metres (``a`` of joint 6).
WRIST_LINK = 0.0091
#: Rotation from frame 6 to the tool-tip frame (dVRK tool-tip transform).
R_6_TIP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])

#: Joint limits (lower, upper) of the six arm joints: rad, rad, m, rad, rad, rad.
JOINT_LOWER = np.array(
    [
        math.radians(-91),
        math.radians(-53),
        0.0,
        math.radians(-260),
        math.radians(-80),
        math.radians(-80),
    ]
)
JOINT_UPPER = np.array(
    [
        math.radians(91),
        math.radians(53),
        0.24,
        math.radians(260),
        math.radians(80),
        math.radians(80),
    ]
)
#: Jaw opening angle limits, rad (the angle between the two jaws).
JAW_LOWER = math.radians(-20.0)
JAW_UPPER = math.radians(80.0)

# Distance from the RCM to the wrist-pitch axis is ``q3 + DH_D[2] + DH_D[3]``.
_INSERTION_OFFSET = DH_D[2] + DH_D[3]  # -0.0156 m


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


#: Constant part of each joint transform, ``Rx(alpha) Tx(a) Rz(theta0) Tz(d0)``: rotation and
#: translation. The joint variable then acts about (or along) the child frame's z axis.
_FIXED_R = [_rx(DH_ALPHA[i]) @ _rz(DH_THETA[i]) for i in range(6)]
_FIXED_T = [np.array([DH_A[i], 0.0, 0.0]) + DH_D[i] * _rx(DH_ALPHA[i])[:, 2] for i in range(6)]


def joint_frame_fixed_transform(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation from frame ``i`` to frame ``i+1`` at zero joint value.

    ``i`` counts from 0. Used to build the URDF (each URDF joint origin is this transform, with
    the joint axis along the child's z).
    """
    return _FIXED_R[i].copy(), _FIXED_T[i].copy()


def forward_frames(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``(6, 3, 3)`` and origins ``(6, 3)`` of DH frames 1..6 in the base frame."""
    rots = np.empty((6, 3, 3))
    origins = np.empty((6, 3))
    r = np.eye(3)
    o = np.zeros(3)
    for i in range(6):
        o = o + r @ _FIXED_T[i]
        r = r @ _FIXED_R[i]
        if i == PRISMATIC_JOINT:
            o = o + q[i] * r[:, 2]
        else:
            r = r @ _rz(float(q[i]))
        rots[i] = r
        origins[i] = o
    return rots, origins


def shaft_direction(q1: float, q2: float) -> np.ndarray:
    """Unit vector from the RCM along the shaft towards the tool (closed form of the FK)."""
    c2 = math.cos(q2)
    return np.array([math.sin(q1) * c2, -math.sin(q2), -math.cos(q1) * c2])


def forward_tip(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool-tip position ``(3,)`` and rotation ``(3, 3)`` in the base frame."""
    rots, origins = forward_frames(q)
    r6 = rots[5]
    r_tip = r6 @ R_6_TIP
    return origins[5] + TOOL_TIP_OFFSET * r_tip[:, 2], r_tip


def tool_points_base(q: np.ndarray) -> np.ndarray:
    """Wrist-pitch point, wrist-yaw point and tool tip ``(3, 3)`` in the base frame."""
    rots, origins = forward_frames(q)
    tip = origins[5] + TOOL_TIP_OFFSET * (rots[5] @ R_6_TIP)[:, 2]
    return np.stack([origins[4], origins[5], tip])


#: Tool-tip orientation at ``q = 0``: jaws pointing straight down.
R_DOWN = forward_tip(np.zeros(6))[1]


def rpy_from_matrix(r: np.ndarray) -> np.ndarray:
    """Extrinsic roll-pitch-yaw ``(3,)`` of a rotation matrix (``R = Rz(y) Ry(p) Rx(r)``)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return np.array([roll, pitch, yaw])


def tool_rpy(r_tip: np.ndarray) -> np.ndarray:
    """Task-space orientation ``[roll, pitch, yaw]`` of a tip rotation (see module docstring)."""
    return rpy_from_matrix(r_tip @ R_DOWN.T)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def inverse_kinematics(tip: np.ndarray, yaw: float, q4_hint: float = 0.0) -> np.ndarray:
    """Joint values ``(6,)`` putting the tool tip at ``tip`` (base frame) pointing down with
    task-space ``yaw`` (roll and pitch zero). Closed form, no iteration.

    The wrist-yaw point lies ``TOOL_TIP_OFFSET`` above the tip. The wrist-pitch point lies in the
    plane through the wrist-yaw point normal to the yaw axis, ``WRIST_LINK`` from the yaw point
    towards the foot of the RCM's perpendicular on that plane (the shaft passes through the RCM).
    Its distance and direction from the RCM give the insertion and the two outer joints; the
    remaining wrist rotation ``R_3^T R_6 = Rz(q4) Ry(q5 - pi/2) Rz(pi/2 - q6) Rx(-pi)`` gives the
    three wrist joints (ZYZ angles). Of the two ZYZ branches the one with the straight wrist at
    ``q = 0`` is used; ``q4`` is taken within ``pi`` of ``q4_hint``. The result is not clipped to
    the joint limits (see :meth:`PSMKinematics.ik`).
    """
    r_tip = _rz(yaw) @ R_DOWN
    r6 = r_tip @ R_6_TIP.T
    z6 = r6[:, 2]
    o6 = tip - TOOL_TIP_OFFSET * r_tip[:, 2]
    foot = float(o6 @ z6) * z6
    to_foot = foot - o6
    o5 = o6 + WRIST_LINK * to_foot / np.linalg.norm(to_foot)
    dist = float(np.linalg.norm(o5))
    s = o5 / dist
    q2 = -math.asin(max(-1.0, min(1.0, float(s[1]))))
    q1 = math.atan2(float(s[0]), -float(s[2]))
    q3 = dist - _INSERTION_OFFSET
    # Rotation of frame 3 (depends on q1, q2 only).
    r3 = _FIXED_R[0] @ _rz(q1) @ _FIXED_R[1] @ _rz(q2) @ _FIXED_R[2]
    n = r3.T @ r6 @ _rx(math.pi)  # = Rz(q4) Ry(q5 - pi/2) Rz(pi/2 - q6)
    # Branch with sin(b) < 0 (b = q5 - pi/2 in (-pi, 0)): the straight wrist is b = -pi/2.
    sb = -math.hypot(float(n[0, 2]), float(n[1, 2]))
    b = math.atan2(sb, float(n[2, 2]))
    a = math.atan2(-float(n[1, 2]), -float(n[0, 2]))
    g = math.atan2(-float(n[2, 1]), float(n[2, 0]))
    q4 = q4_hint + _wrap(a - q4_hint)
    q5 = b + math.pi / 2
    q6 = _wrap(math.pi / 2 - g)
    return np.array([q1, q2, q3, q4, q5, q6])


@dataclass
class PSMKinematics:
    """The PSM placed in the world with its RCM at ``rcm`` (base frame axes = world axes).

    Attributes:
        rcm: world position of the remote centre of motion, metres.
    """

    rcm: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.2]))

    def __post_init__(self) -> None:
        self.rcm = np.asarray(self.rcm, dtype=np.float64)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World tool-tip position ``(3,)`` and task-space ``[roll, pitch, yaw]``."""
        tip, r_tip = forward_tip(q)
        return tip + self.rcm, tool_rpy(r_tip)

    def tool_points(self, q: np.ndarray) -> np.ndarray:
        """World positions of wrist pitch, wrist yaw and tip ``(3, 3)``."""
        return tool_points_base(q) + self.rcm

    def ik(self, tip: np.ndarray, yaw: float, q4_hint: float = 0.0) -> np.ndarray:
        """Joint targets for a world tip position and yaw, clipped to the joint limits."""
        q = inverse_kinematics(np.asarray(tip, dtype=np.float64) - self.rcm, yaw, q4_hint)
        return np.clip(q, JOINT_LOWER, JOINT_UPPER)
