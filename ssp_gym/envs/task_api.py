"""What a PSM task defines, and the goal-dict API computed from it (no simulator here).

:class:`TaskAPI` is the base of :class:`~ssp_gym.envs.psm_env.PSMEnv` that holds the task hooks
with their defaults (the episode sample, the task's bodies, its observation features, achieved
goal and success, the scripted expert's action and path) and the goal-dict API over them. A task
(:mod:`ssp_gym.envs.tasks`) overrides the hooks; the simulation, the servo and the zone checks are
in :mod:`ssp_gym.envs.psm_env`, the zones' bookkeeping in :mod:`ssp_gym.envs.zone_management`.

Goal-dict API. :class:`~ssp_gym.envs.psm_env.PSMEnv` is a
:class:`gymnasium_robotics.core.GoalEnv` (observation dict with ``observation``,
``achieved_goal`` and ``desired_goal``; vectorised ``compute_reward``, ``compute_terminated``
and ``compute_truncated`` over ``(achieved_goal, desired_goal, info)`` that agree with
:meth:`PSMEnv.step <ssp_gym.envs.psm_env.PSMEnv.step>`), so SB3's ``HerReplayBuffer`` and any
code that checks for a ``GoalEnv`` work unchanged. Importing gymnasium-robotics registers its own
(MuJoCo) envs and imports MuJoCo's Python bindings, but no MuJoCo simulation is ever built here.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any, ClassVar

import numpy as np

# gymnasium-robotics prints a version notice about its Adroit envs to stderr when imported;
# it concerns none of the SSP envs, so it is kept off the user's terminal.
with contextlib.redirect_stderr(io.StringIO()):
    from gymnasium_robotics.core import GoalEnv

__all__ = ["TaskAPI"]


def _info_flags(info: Any, key: str, batch: tuple[int, ...]) -> np.ndarray:
    """``info[key]`` as a bool array of shape ``batch``: ``info`` is one info dict (a scalar or
    an array under ``key``) or a sequence / array of info dicts, one per batch entry."""
    if isinstance(info, dict):
        return np.broadcast_to(np.asarray(info.get(key, False), dtype=bool), batch).copy()
    flags = np.array([bool(i.get(key, False)) for i in np.ravel(np.asarray(info, dtype=object))],
                     dtype=bool)
    if flags.size != int(np.prod(batch)):
        raise ValueError(f"info holds {flags.size} info dicts for a batch of shape {batch}")
    return flags.reshape(batch)


class TaskAPI(GoalEnv):
    """The task hooks of a PSM env (overridden by each task) and the goal-dict API over them.

    The env class provides the arm's state (``_tip``, ``_rpy``, ``_jaw``), the episode's
    ``goal``, ``terminate_on_collision`` and the action scales ``max_position_step`` and
    ``max_yaw_step`` (which the experts' :meth:`_move_action` divides by).
    """

    # What the env class provides (declared for type checkers; set by the env).
    _tip: np.ndarray
    _rpy: np.ndarray
    _jaw: float
    goal: np.ndarray
    terminate_on_collision: bool
    max_position_step: float
    max_yaw_step: float

    #: Number of task features appended to the robot part of the observation.
    task_obs_dim: ClassVar[int] = 0
    #: Whether the jaw action grasps objects.
    has_grasp: ClassVar[bool] = False
    #: Success distance threshold, metres.
    distance_threshold: ClassVar[float] = 0.005

    # ------------------------------------------------------------------ task hooks
    def _sample_episode(self, rng: np.random.Generator) -> None:
        """Sample the episode: set ``start_position``, ``start_yaw``, ``goal``,
        ``first_target`` and any task state (object poses). Must not touch the simulator."""
        raise NotImplementedError

    def _build_task_scene(self) -> None:
        """Create the task's bodies in the freshly reset simulator."""

    def _task_obs(self) -> np.ndarray:
        """The task features of the observation, shape ``(task_obs_dim,)``."""
        return np.zeros(0)

    def _achieved_goal(self) -> np.ndarray:
        """The achieved goal (defaults to the tool-tip position)."""
        return self._tip.copy()

    def _is_success(self, achieved: np.ndarray, desired: np.ndarray) -> bool:
        return bool(self.compute_reward(achieved, desired, {}) == 0.0)

    def _after_step(self) -> None:
        """Task bookkeeping after each control step (e.g. path progress)."""

    def _extra_info(self) -> dict[str, Any]:
        return {}

    def _grasp_point(self) -> np.ndarray | None:
        """World point where the jaws must be to grasp the task object (``None``: no object)."""
        return None

    def _graspable_body(self) -> int | None:
        return None

    def oracle_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The scripted expert's action for ``obs`` (ignores no-go zones)."""
        raise NotImplementedError

    def reference_path(self) -> np.ndarray:
        """Waypoints ``(K, 3)`` (world, metres) a path follower tracks this episode."""
        raise NotImplementedError

    # ------------------------------------------------------------------ expert helpers
    def _move_action(
        self,
        delta: np.ndarray,
        yaw_error: float = 0.0,
        jaw: float = 0.0,
    ) -> np.ndarray:
        """Action moving the tool by ``delta`` (metres) along a straight line, at most one full
        step; direction-preserving saturation."""
        a = np.zeros(5, dtype=np.float32)
        move = np.asarray(delta, dtype=np.float64) / self.max_position_step
        peak = float(np.max(np.abs(move)))
        if peak > 1.0:
            move = move / peak
        a[:3] = move
        a[3] = float(np.clip(yaw_error / self.max_yaw_step, -1.0, 1.0))
        a[4] = jaw
        return a

    # ------------------------------------------------------------------ goal-dict API
    def _robot_obs(self) -> np.ndarray:
        return np.concatenate((self._tip, self._rpy, (self._jaw,)))

    def _get_obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": np.concatenate((self._robot_obs(), self._task_obs())),
            "achieved_goal": self._achieved_goal(),
            "desired_goal": self.goal.copy(),
        }

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        """Sparse reward, vectorised over leading batch dimensions: ``0`` within
        ``distance_threshold`` of the goal, else ``-1``."""
        d = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(d > self.distance_threshold).astype(np.float64)

    def compute_terminated(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        """Termination as :meth:`PSMEnv.step <ssp_gym.envs.psm_env.PSMEnv.step>` decides it,
        vectorised over leading batch dimensions.

        Success never terminates (gymnasium-robotics convention); a collision does when the env
        was made with ``terminate_on_collision=True``. The collision flag is read from
        ``info["collision"]``: ``info`` is one step's info dict (a bool per batch entry may
        also be given as an array under that key) or a sequence / array of info dicts, one per
        batch entry, as SB3's ``HerReplayBuffer`` passes them. Returns a bool array of the
        batch shape (0-d for one goal pair).
        """
        batch = np.shape(achieved_goal)[:-1]
        if not self.terminate_on_collision:
            return np.zeros(batch, dtype=bool)
        return _info_flags(info, "collision", batch)

    def compute_truncated(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        """Truncation by the env itself, vectorised: always ``False``.

        The episode length is the registered ``TimeLimit`` (100 steps), which truncates from
        outside; no goal pair truncates an episode. Returns a bool array of the batch shape.
        """
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)
