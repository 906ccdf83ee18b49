"""SurRoL-style da Vinci PSM environments in PyBullet.

Modules, read in this order:

* :mod:`ssp_gym.envs.kinematics` -- the PSM's modified-DH kinematics and closed-form IK (numpy);
* :mod:`ssp_gym.envs.psm_urdf` -- the URDF generated from those parameters (``assets/psm.urdf``);
* :mod:`ssp_gym.envs.zones` -- no-go zone geometry, ``nogo=`` parsing, validation, drawing;
* :mod:`ssp_gym.envs.plan` -- a task's reference plan (waypoints, yaw targets, gripper events);
* :mod:`ssp_gym.envs.arm` -- :class:`~ssp_gym.envs.arm.PSMArm`, one arm in the simulator
  (servo targets, measured state, tool points, grasp);
* :mod:`ssp_gym.envs.settings` -- the env's constructor settings, their limits and checks;
* :mod:`ssp_gym.envs.zone_management` -- the env's side of the zones (``nogo=`` spec, each
  episode's placement, ``set_nogo``, what a safety layer reads), a mixin of ``PSMEnv``;
* :mod:`ssp_gym.envs.task_api` -- the task hooks and the goal-dict API over them, a base of
  ``PSMEnv``;
* :mod:`ssp_gym.envs.psm_env` -- :class:`~ssp_gym.envs.psm_env.PSMEnv`, the base environment
  (Cartesian servo control, zone checks at every physics substep, rendering);
* :mod:`ssp_gym.envs.bimanual` -- :class:`~ssp_gym.envs.bimanual.BimanualPSMEnv`, the two-arm
  base environment (two arms facing each other, handover grasps, instrument clash checks);
* :mod:`ssp_gym.envs.tasks` -- the seven registered tasks;
* :mod:`ssp_gym.envs.registration` -- the Gymnasium ids (run by ``import ssp_gym``).

This package ``__init__`` imports nothing, so ``import ssp_gym`` stays light: PyBullet loads when
an environment is made.
"""
