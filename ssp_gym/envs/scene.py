"""The PyBullet world of every PSM task: physics settings, the arm, the tray, the joint servos.

Functions over a PyBullet client id, used by :class:`~ssp_gym.envs.psm_env.PSMEnv`; the task
bodies (needle, gauze, pegs) are added by each task's ``_build_task_scene``.
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from ssp_gym.envs.psm_urdf import URDF_PATH

__all__ = ["MOTOR_FORCE", "MOTOR_MAX_VELOCITY", "N_JOINTS", "command_arm", "load_arm",
           "place_arm", "reset_world", "SOLVER_ITERATIONS"]

#: Arm joints plus the two jaws.
N_JOINTS = 8
#: Force limits of the motors (N or N m) and velocity caps (rad/s or m/s), per joint.
MOTOR_FORCE = (20.0, 20.0, 50.0, 5.0, 5.0, 5.0, 1.0, 1.0)
MOTOR_MAX_VELOCITY = (3.0, 3.0, 0.5, 10.0, 10.0, 10.0, 10.0, 10.0)
#: PyBullet's constraint solver iterations per physics step.
SOLVER_ITERATIONS = 20
#: Half extents of the tray (metres); its top surface is ``z = 0``.
TRAY_HALF_EXTENTS = (0.075, 0.075, 0.005)


def reset_world(client: int, physics_dt: float, rcm: np.ndarray, gui: bool) -> tuple[int, int]:
    """An empty world with gravity, the arm (base at the remote centre of motion ``rcm``) and the
    tray; returns ``(robot, tray)`` body ids. With ``gui`` the GUI stops drawing until
    :func:`show` (building is faster without it)."""
    p.resetSimulation(physicsClientId=client)
    if gui:
        p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 0, physicsClientId=client)
    p.setGravity(0.0, 0.0, -9.81, physicsClientId=client)
    p.setPhysicsEngineParameter(
        fixedTimeStep=physics_dt,
        numSubSteps=0,
        numSolverIterations=SOLVER_ITERATIONS,
        deterministicOverlappingPairs=1,
        physicsClientId=client,
    )
    robot = load_arm(client, rcm)
    half = list(TRAY_HALF_EXTENTS)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.45, 0.6, 0.5, 1.0],
                              physicsClientId=client)
    tray = p.createMultiBody(0.0, col, vis, [0.0, 0.0, -half[2]], physicsClientId=client)
    p.changeDynamics(tray, -1, lateralFriction=1.0, physicsClientId=client)
    return robot, tray


def load_arm(client: int, rcm: np.ndarray) -> int:
    """Add a PSM with its base (the remote centre of motion) at ``rcm``; returns its body id."""
    return p.loadURDF(str(URDF_PATH), basePosition=rcm.tolist(), useFixedBase=True,
                      physicsClientId=client)


def show(client: int, camera_target: tuple[float, float, float]) -> None:
    """Point the GUI camera at the workspace and resume drawing."""
    p.resetDebugVisualizerCamera(cameraDistance=0.16, cameraYaw=50.0, cameraPitch=-35.0,
                                 cameraTargetPosition=camera_target, physicsClientId=client)
    p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 1, physicsClientId=client)


def place_arm(client: int, robot: int, q: np.ndarray, jaw: float) -> None:
    """Set the arm's joints to ``q`` (6,) and the jaw opening to ``jaw`` (rad), at rest."""
    for j in range(6):
        p.resetJointState(robot, j, float(q[j]), physicsClientId=client)
    p.resetJointState(robot, 6, 0.5 * jaw, physicsClientId=client)
    p.resetJointState(robot, 7, -0.5 * jaw, physicsClientId=client)


def command_arm(client: int, robot: int, q_target: np.ndarray, jaw: float, gain: float) -> None:
    """Position-control targets for the arm (``q_target`` (6,)) and the jaws; ``gain`` is the
    motors' position gain (the share of the error removed per physics step)."""
    targets = (*q_target.tolist(), 0.5 * jaw, -0.5 * jaw)
    for j in range(N_JOINTS):
        p.setJointMotorControl2(
            robot, j, p.POSITION_CONTROL, targetPosition=targets[j], force=MOTOR_FORCE[j],
            maxVelocity=MOTOR_MAX_VELOCITY[j], positionGain=gain, velocityGain=1.0,
            physicsClientId=client,
        )
