"""PSM kinematics: DH forward kinematics, closed-form IK, the generated URDF."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssp_gym.envs import kinematics as kin
from ssp_gym.envs.psm_env import RCM, WORKSPACE_HIGH, WORKSPACE_LOW
from ssp_gym.envs.psm_urdf import URDF_PATH, build_urdf


def _dh(i: int, q: float) -> np.ndarray:
    """One modified-DH transform written out from the textbook formula."""
    a, alpha, d, theta = kin.DH_A[i], kin.DH_ALPHA[i], kin.DH_D[i], kin.DH_THETA[i]
    if i == 2:
        d += q
    else:
        theta += q
    ca, sa, ct, st_ = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st_, 0.0, a],
            [st_ * ca, ct * ca, -sa, -sa * d],
            [st_ * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def test_forward_kinematics_matches_textbook_dh() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(kin.JOINT_LOWER, kin.JOINT_UPPER)
        t = np.eye(4)
        for i in range(6):
            t = t @ _dh(i, q[i])
        rots, origins = kin.forward_frames(q)
        np.testing.assert_allclose(origins[5], t[:3, 3], atol=1e-12)
        np.testing.assert_allclose(rots[5], t[:3, :3], atol=1e-12)
        tip, _ = kin.forward_tip(q)
        # The tip is 0.0102 m past the wrist-yaw point.
        assert np.linalg.norm(tip - origins[5]) == pytest.approx(0.0102, abs=1e-12)


def test_straight_tool_points_down_and_rcm_is_fixed() -> None:
    q = np.zeros(6)
    q[2] = 0.15
    tip, r_tip = kin.forward_tip(q)
    # Straight tool: tip on the vertical through the RCM, insertion + wrist + tip offsets deep.
    np.testing.assert_allclose(tip[:2], 0.0, atol=1e-12)
    assert tip[2] == pytest.approx(-(0.15 - 0.0156 + 0.0091 + 0.0102), abs=1e-12)
    np.testing.assert_allclose(r_tip[:, 2], [0.0, 0.0, -1.0], atol=1e-12)
    # Frames 1 and 2 sit at the RCM whatever the joints.
    _, origins = kin.forward_frames(np.array([0.5, -0.3, 0.1, 1.0, 0.2, -0.2]))
    np.testing.assert_allclose(origins[:2], 0.0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(WORKSPACE_LOW[0], WORKSPACE_HIGH[0]),
    y=st.floats(WORKSPACE_LOW[1], WORKSPACE_HIGH[1]),
    z=st.floats(WORKSPACE_LOW[2], WORKSPACE_HIGH[2]),
    yaw=st.floats(-math.pi / 2, math.pi / 2),
)
def test_ik_round_trip_over_the_workspace(x: float, y: float, z: float, yaw: float) -> None:
    model = kin.PSMKinematics(rcm=RCM)
    target = np.array([x, y, z])
    q = model.ik(target, yaw)
    assert np.all(q >= kin.JOINT_LOWER) and np.all(q <= kin.JOINT_UPPER)
    tip, rpy = model.fk(q)
    np.testing.assert_allclose(tip, target, atol=1e-9)
    np.testing.assert_allclose(rpy, [0.0, 0.0, yaw], atol=1e-9)


def test_shipped_urdf_is_the_generated_one() -> None:
    assert URDF_PATH.read_text() == build_urdf()


def test_urdf_link_frames_equal_numpy_fk() -> None:
    cid = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(URDF_PATH), RCM.tolist(), useFixedBase=True, physicsClientId=cid)
        assert p.getNumJoints(robot, physicsClientId=cid) == 8
        kinds = [p.getJointInfo(robot, j, physicsClientId=cid)[2] for j in range(6)]
        assert kinds == [p.JOINT_REVOLUTE] * 2 + [p.JOINT_PRISMATIC] + [p.JOINT_REVOLUTE] * 3
        for j in range(6):
            info = p.getJointInfo(robot, j, physicsClientId=cid)
            assert info[8] == pytest.approx(kin.JOINT_LOWER[j])
            assert info[9] == pytest.approx(kin.JOINT_UPPER[j])
        q = np.array([0.3, -0.2, 0.17, 0.8, -0.4, 0.5])
        for j in range(6):
            p.resetJointState(robot, j, q[j], physicsClientId=cid)
        rots, origins = kin.forward_frames(q)
        for j in range(6):
            state = p.getLinkState(robot, j, computeForwardKinematics=True, physicsClientId=cid)
            np.testing.assert_allclose(np.array(state[4]) - RCM, origins[j], atol=1e-6)
            r = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            np.testing.assert_allclose(r, rots[j], atol=1e-6)  # float32 inside PyBullet
    finally:
        p.disconnect(cid)
