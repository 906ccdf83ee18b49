"""The PSM base environment: robot, tray, Cartesian servo control, no-go zones, rendering.

Task environments (:mod:`ssp_gym.envs.tasks`) subclass :class:`PSMEnv` and only say what differs:
how an episode is sampled, which objects the scene holds, the task features of the observation,
the achieved goal, success and the scripted expert (their hooks, and the goal-dict API of
``gymnasium_robotics.core.GoalEnv`` computed from them, are in :mod:`ssp_gym.envs.task_api`).

Control. The action ``[dx, dy, dz, dyaw, jaw]`` in ``[-1, 1]`` (values outside are clipped) sets a
target tool pose relative to the *measured* one: position ``+ max_position_step * [dx, dy, dz]``
(default 5 mm per 0.1 s control step, so the tool moves at most about 5 cm/s), clipped to the
workspace box, and yaw ``+ max_yaw_step * dyaw`` (default 10 degrees per step, clipped to
``+-YAW_LIMIT``); roll and pitch are held at zero (jaws pointing down). The closed-form inverse
kinematics turns the target into joint targets, which PyBullet position-control motors track with
a finite force, a velocity cap and a position gain chosen so that each joint responds like a
first-order lag with time constant ``servo_time_constant`` (default 0.05 s). The tool therefore
lags its target the way a servoed arm does, smoothly and repeatably, without overshoot. The jaw
entry sets the jaw opening (``-1`` closed at -20 degrees, ``+1`` open at 80 degrees); in tasks with
a grasp, ``jaw < 0`` grasps an object whose grasp point is within ``grasp_radius`` (4 mm) of the
tip -- a rigid attachment to the wrist, like SurRoL's fixed constraint (see
:meth:`PSMEnv._carry_held`) -- and ``jaw > 0`` releases it.

No-go zones (see :mod:`ssp_gym.envs.zones`) are virtual. At every physics substep the env checks
the *distal tool segment*: the wrist-pitch point, the wrist-yaw point, the tool tip and the
midpoints between them (5 points, about 2 cm of tool). ``info`` then reports, for the control step
just taken:

* ``collision`` -- some checked point was strictly inside a zone at some substep;
* ``cost`` -- ``1.0`` on collision else ``0.0`` (safety-gymnasium convention);
* ``safe_margin`` -- the smallest signed distance (metres, negative inside) of the *tool tip* to
  any zone over the substeps of the step; ``float('inf')`` when there is no zone;
* ``tool_margin`` -- the same over all checked tool points;
* ``is_success`` -- the task's success test on the state after the step.

Zones may move; the env's side of the zones (the ``nogo=`` spec, each episode's placement,
``set_nogo``, what a safety layer reads, moving zones on the episode's clock) is
:class:`~ssp_gym.envs.zone_management.ZoneManagement`, a mixin of :class:`PSMEnv`.

The episode is never terminated by success (gymnasium-robotics convention; the time limit of 100
steps truncates it). With ``terminate_on_collision=True`` a collision terminates it.

Coordinates: world frame, metres, z up. The tray's top surface is ``z = 0``; the remote centre of
motion sits at ``RCM``; the task workspace is the box ``WORKSPACE_LOW .. WORKSPACE_HIGH``
(10 x 10 x 7 cm below the RCM, as in SurRoL; the command clips and their public names are in
:mod:`ssp_gym.envs.clips`).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar

import numpy as np
import pybullet as p
from gymnasium import spaces

from ssp_gym.envs import kinematics as kin
from ssp_gym.envs import scene
from ssp_gym.envs.arm import YAW_LIMIT, PSMArm
from ssp_gym.envs.behaviour import frame_arrays, pose_anchor
from ssp_gym.envs.clips import WORKSPACE_HIGH, WORKSPACE_LOW, CommandClips
from ssp_gym.envs.episode_zones import substep_times
from ssp_gym.envs.plan import ReferencePlan
from ssp_gym.envs.render import CAMERA_TARGET, Camera, display_available
from ssp_gym.envs.settings import (
    MAX_PHYSICS_DT,
    MAX_PHYSICS_SUBSTEPS,
    MAX_POSITION_STEP,
    MAX_RENDER_SIZE,
    MAX_YAW_STEP,
    check_settings,
)
from ssp_gym.envs.task_api import TaskAPI
from ssp_gym.envs.tool import tool_point_geometry, tool_points_from_frames, zone_margins
from ssp_gym.envs.zone_management import MAX_SAMPLE_TRIES, ZONE_CLEARANCE, ZoneManagement
from ssp_gym.envs.zones import NogoSpec, draw_zones, move_drawn_zones

# The clips', the settings' and the zones' constants are re-exported: code written before they
# moved to ssp_gym.envs.clips, .arm, .settings and .zone_management imports them from here.
__all__ = [
    "MAX_PHYSICS_DT",
    "MAX_PHYSICS_SUBSTEPS",
    "MAX_POSITION_STEP",
    "MAX_RENDER_SIZE",
    "MAX_SAMPLE_TRIES",
    "MAX_YAW_STEP",
    "OBS_BOUND",
    "PSMEnv",
    "RCM",
    "WORKSPACE_HIGH",
    "WORKSPACE_LOW",
    "YAW_LIMIT",
    "ZONE_CLEARANCE",
]

#: World position of the remote centre of motion, metres.
RCM = np.array([0.0, 0.0, 0.2])

#: Bound of every observation entry (metres, radians, fractions are all far inside).
OBS_BOUND = 10.0


def _arm_alias(name: str) -> property:
    """``self.arm.<name>`` under the single-arm env's own name (what ``step`` and the tasks
    read: ``_tip``, ``_rpy``, ``_q`` ...)."""
    return property(lambda self: getattr(self.arm, name),
                    lambda self, value: setattr(self.arm, name, value),
                    doc=f"The arm's ``{name}`` (:class:`~ssp_gym.envs.arm.PSMArm`).")


class PSMEnv(ZoneManagement, CommandClips, TaskAPI):
    """Base class of the SSP tasks: one dVRK PSM above a tray in its own PyBullet client.

    Args:
        render_mode: ``None``, ``"rgb_array"`` (headless TinyRenderer, no GPU or display) or
            ``"human"`` (PyBullet GUI).
        nogo: no-go zones: ``None``, ``"sphere"``, ``"cylinder"`` (a default zone on the straight
            route from the tool's start to its first target, re-placed every episode), a zone dict
            or a list of those (see :func:`ssp_gym.envs.zones.parse_nogo`). Malformed specs raise
            :class:`ValueError` here, before a simulator exists. An episode sample is redrawn
            from the same generator when a zone contains, or comes within ``ZONE_CLEARANCE``
            of, its start, object, first target or goal, or of the checked tool above any pose
            the task needs (``TOOL_COLUMN``: a task must stay solvable without a collision);
            after ``MAX_SAMPLE_TRIES`` failures :meth:`reset` raises :class:`ValueError`.
        terminate_on_collision: end the episode (``terminated=True``) on a collision.
        control_dt: control period, seconds.
        physics_substeps: physics steps per control step (physics period
            ``control_dt / physics_substeps``); zones are checked after each.
        max_position_step: position offset of the target per unit action, metres per step.
        max_yaw_step: yaw offset of the target per unit action, rad per step.
        servo_time_constant: time constant of the joint servos' first-order response, seconds.
        render_width: width of ``rgb_array`` frames, pixels.
        render_height: height of ``rgb_array`` frames, pixels.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    # The arm's state under the names step() and the tasks use (the arm is ``self.arm``).
    _tip = _arm_alias("tip")
    _rpy = _arm_alias("rpy")
    _jaw = _arm_alias("jaw")
    _q = _arm_alias("q")
    _robot = _arm_alias("robot")
    _jaw_target = _arm_alias("jaw_target")
    _held_body = _arm_alias("held_body")
    kinematics = _arm_alias("kinematics")

    #: Names of the phases :meth:`behaviour_frame` reports (a phase is an index into these).
    behaviour_phases: ClassVar[tuple[str, ...]] = ("reach",)

    def __init__(
        self,
        render_mode: str | None = None,
        nogo: NogoSpec = None,
        terminate_on_collision: bool = False,
        control_dt: float = 0.1,
        physics_substeps: int = 10,
        max_position_step: float = 0.005,
        max_yaw_step: float = math.radians(10.0),
        servo_time_constant: float = 0.05,
        render_width: int = 320,
        render_height: int = 240,
    ) -> None:
        # Every argument is checked before a simulator exists.
        (terminate_on_collision, control_dt, physics_substeps, max_position_step, max_yaw_step,
         servo_time_constant) = check_settings(
            render_mode, self.metadata["render_modes"], terminate_on_collision, control_dt,
            physics_substeps, max_position_step, max_yaw_step, servo_time_constant,
            render_width, render_height)  # ssp_gym.envs.settings: the limits and their reasons
        self.render_mode = render_mode
        self.terminate_on_collision = bool(terminate_on_collision)
        self.control_dt = float(control_dt)
        self.physics_substeps = int(physics_substeps)
        self.physics_dt = self.control_dt / self.physics_substeps
        self.max_position_step = float(max_position_step)
        self.max_yaw_step = float(max_yaw_step)
        self.servo_time_constant = float(servo_time_constant)
        self.render_width = int(render_width)
        self.render_height = int(render_height)
        self._init_zones(nogo)  # malformed specs raise here
        #: The PSM (:class:`~ssp_gym.envs.arm.PSMArm`): its servo, state and grasp.
        self.arm = PSMArm(RCM)

        # Loose finite bounds (every entry is metres, radians or a fraction, far inside +-10).
        obs_dim = 7 + self.task_obs_dim
        goal_space = spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(3,), dtype=np.float64)
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(
                    -OBS_BOUND, OBS_BOUND, shape=(obs_dim,), dtype=np.float64
                ),
                "achieved_goal": goal_space,
                "desired_goal": goal_space,
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)

        # Episode state (filled by reset).
        self.goal = np.zeros(3)
        self.start_position = np.zeros(3)
        self.start_yaw = 0.0
        self.first_target = np.zeros(3)
        self._plan: ReferencePlan | None = None
        self._needs_reset = True
        self._elapsed_steps = 0

        use_gui = render_mode == "human" and display_available()
        if render_mode == "human" and not use_gui:
            warnings.warn(
                "render_mode='human' needs a display (DISPLAY is not set); running headless "
                "instead. Use render_mode='rgb_array' to get frames without a display.",
                stacklevel=2,
            )
        self._client = p.connect(p.GUI if use_gui else p.DIRECT)
        self._zone_bodies = []
        self._camera = Camera(self.render_width, self.render_height)

    # ------------------------------------------------------------------ task hooks
    # (the others, with the goal-dict API, are in ssp_gym.envs.task_api.TaskAPI)
    def behaviour_frame(self, obs: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Anchor ``(..., 6)`` and phase ``(...)`` of the behavioural barrier for a goal-dict
        observation or a batch (:mod:`ssp_gym.envs.behaviour`). Here: one phase,
        :attr:`behaviour_phases` ``("reach",)``, anchored at the desired goal, orientation
        measured absolutely. Reads only ``obs``, so it works on recorded demonstrations."""
        _, goal = frame_arrays(obs)
        return pose_anchor(goal), np.zeros(goal.shape[:-1], dtype=np.int64)

    def reference_plan(self) -> ReferencePlan:
        """The :class:`~ssp_gym.envs.plan.ReferencePlan` of this episode (built once per
        episode by :meth:`_make_reference_plan`; the same object until the next reset)."""
        if self._plan is None:
            self._plan = self._make_reference_plan()
        return self._plan

    def _make_reference_plan(self) -> ReferencePlan:
        """The plan: ``reference_path()``, the yaw to hold on the way (here the start yaw,
        ``observation[5]`` at reset, throughout) and the gripper events (here none). It reads
        what ``reference_path()`` reads and the start yaw; tasks with a grasp or a yaw target
        override it and say what they read."""
        path = self.reference_path()
        return ReferencePlan(path, np.full(len(path), float(self.start_yaw)))

    # ------------------------------------------------------------------ Gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Sample a new episode from the seed and rebuild the scene.

        The whole simulator is reset and rebuilt (a few milliseconds) so that an episode depends
        only on its seed, never on the episodes before it. ``options`` is not used.
        """
        super().reset(seed=seed)
        # Until the new episode is built, step() refuses to run (a failed reset leaves no
        # half-made episode behind); sampling and zone checks happen before the simulator changes.
        self._needs_reset = True
        self._plan = None
        zones = self._sample_with_zones()
        self._substeps_done = 0  # the episode's clock (zone motion is a function of it)
        self.zones = zones
        self._build_simulation()
        self._needs_reset = False
        self._elapsed_steps = 0
        self._read_state()
        margins = zone_margins(self.zones, self._tool_points_now())
        obs = self._get_obs()
        info = self._info(obs, collision=False, tip_margin=margins[0], tool_margin=margins[1])
        return obs, info

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply ``action`` for one control period (see the module docstring)."""
        a = self._check_action(action)
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        cid = self._client
        target = np.clip(self._tip + self.max_position_step * a[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
        target_yaw = float(np.clip(self._rpy[2] + self.max_yaw_step * a[3], -YAW_LIMIT, YAW_LIMIT))
        q_target = self.kinematics.ik(target, target_yaw, q4_hint=float(self._q[3]))
        if self.has_grasp:
            self._jaw_target = kin.JAW_LOWER + 0.5 * (a[4] + 1.0) * (kin.JAW_UPPER - kin.JAW_LOWER)
        self._command(q_target, self._jaw_target)

        # The zone check needs the tool points of every substep; they are gathered as raw link
        # frames (one getLinkStates call per substep, shared with carrying a held object) and
        # turned into points and distances once per control step.
        zone_set = self._zone_set
        check = bool(zone_set)
        held = self._held_body is not None
        robot = self._robot
        frames: list[tuple[float, ...]] = []
        times = substep_times(self._substeps_done, self.physics_substeps, self.physics_dt)
        # moving zones are drawn where they are at every substep (only drawn when rendering)
        drawn = zone_set.centers(times) if zone_set.moving and self._zone_bodies else None
        for j in range(self.physics_substeps):
            p.stepSimulation(physicsClientId=cid)
            if drawn is not None:
                move_drawn_zones(self._zone_bodies, zone_set.anchored, drawn[:, j], cid)
            if check:
                s5, s6 = p.getLinkStates(robot, (4, 5), computeForwardKinematics=True,
                                         physicsClientId=cid)
                frames.append((*s5[4], *s6[4], *s6[5]))
                if held:
                    self._carry_held(s6)
            elif held:
                self._carry_held()
        self._substeps_done += self.physics_substeps
        tip_margin, tool_margin = (
            zone_set.margins(tool_points_from_frames(np.array(frames)).reshape(-1, 3), times)
            if check else (math.inf, math.inf))
        self._read_state()
        if self.has_grasp:
            self._update_grasp(float(a[4]))
        self._after_step()
        self._elapsed_steps += 1
        collision = tool_margin < 0.0
        obs = self._get_obs()
        info = self._info(obs, collision, tip_margin, tool_margin)
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        terminated = bool(collision and self.terminate_on_collision)
        return obs, reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        """An RGB frame ``(H, W, 3)`` uint8 in ``rgb_array`` mode (TinyRenderer, headless), zones
        translucent (:class:`ssp_gym.envs.render.Camera`). In ``"human"`` mode the PyBullet GUI
        shows the simulation live and this returns ``None``."""
        if self.render_mode != "rgb_array":
            return None
        return self._camera.frame(self._client, self._zone_bodies)

    def close(self) -> None:
        """Disconnect this env's PyBullet client (idempotent)."""
        if getattr(self, "_client", -1) >= 0:
            try:
                p.disconnect(physicsClientId=self._client)
            except p.error:  # already gone
                pass
            self._client = -1

    # ------------------------------------------------------------------ internals
    def _check_action(self, action: np.ndarray) -> np.ndarray:
        if np.iscomplexobj(action):  # float64 conversion would silently drop the imaginary part
            raise ValueError(f"action must be real numbers, got a complex array {action!r}")
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"action must be an array of 5 numbers [dx, dy, dz, dyaw, jaw], got {action!r}"
            ) from exc
        if a.shape != (5,):
            raise ValueError(
                f"action must have shape (5,) = [dx, dy, dz, dyaw, jaw], got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite (no NaN or inf), got {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _build_simulation(self) -> None:
        cid = self._client
        self._zone_bodies: list[int] = []
        gui = self.render_mode == "human"
        robot, self._tray = scene.reset_world(cid, self.physics_dt, RCM, gui)
        self._build_task_scene()
        q0 = self.kinematics.ik(self.start_position, self.start_yaw)
        jaw = 0.0 if not self.has_grasp else kin.JAW_UPPER
        self.arm.place(cid, robot, q0, jaw, self._position_gain)
        if self.render_mode is not None:
            self._draw_markers()
            self._zone_bodies = draw_zones(self.zones, cid)
        if gui:
            scene.show(cid, CAMERA_TARGET)

    @property
    def _position_gain(self) -> float:
        """Position gain of PyBullet's motors: the share of the error removed per physics step,
        so that each joint responds like a first-order lag of ``servo_time_constant``."""
        return min(1.0, self.physics_dt / self.servo_time_constant)

    def _command(self, q_target: np.ndarray, jaw: float) -> None:
        self.arm.command(q_target, jaw)

    def _read_state(self) -> None:
        self.arm.read_state()

    def tool_points(self) -> np.ndarray:
        """World positions ``(5, 3)`` of the checked tool points now, in this order: wrist-pitch
        point, wrist-yaw point, tool tip, midpoint pitch-yaw, midpoint yaw-tip."""
        return self._tool_points_now()

    def tool_point_offsets(self) -> np.ndarray:
        """The checked tool points relative to the tool tip ``(5, 3)``, now.

        With roll and pitch held, the wrist-yaw point is always ``TOOL_TIP_OFFSET`` (10.2 mm)
        straight above the tip; the wrist-pitch point is ``WRIST_LINK`` (9.1 mm) further, towards
        the shaft, so its horizontal part (at most ``WRIST_LINK * sin(shaft tilt)``, about 5 mm in
        this workspace) turns with the yaw and with the shaft's tilt.
        """
        return self._tool_points_now() - self._tip

    def tool_point_geometry(self, pad: float = 0.001) -> dict[str, Any]:
        """How the checked tool points hang off the tip over the workspace box grown by ``pad``
        metres and every yaw (:func:`ssp_gym.envs.tool.tool_point_geometry`)."""
        return tool_point_geometry(RCM, WORKSPACE_LOW, WORKSPACE_HIGH, pad)

    # ------------------------------------------------------------------ safety-layer contract
    # (ssp_gym.safety.protocols.SafetyEnv: what a safety layer may read from this env; the zones'
    # part is in ssp_gym.envs.zone_management.ZoneManagement)
    def plant_config(self) -> dict[str, float | int]:
        """The settings a dynamics model of this env depends on (recorded in every fitted model
        and compared by the safety filter)."""
        return {
            "control_dt": self.control_dt,
            "physics_substeps": self.physics_substeps,
            "max_position_step": self.max_position_step,
            "max_yaw_step": self.max_yaw_step,
            "servo_time_constant": self.servo_time_constant,
        }

    def _tool_points_now(self) -> np.ndarray:
        """The 5 checked tool points ``(5, 3)`` from the simulator's current link frames."""
        return self.arm.tool_points()

    def _update_grasp(self, jaw_action: float) -> None:
        """Grasp (closing jaws, tip within ``grasp_radius`` of the grasp point) or release."""
        if jaw_action > 0.0 and self.arm.held_body is not None:
            self.arm.release()
        elif jaw_action < 0.0 and self.arm.held_body is None:
            body = self._graspable_body()
            point = self._grasp_point()
            if body is None or point is None:
                return
            if float(np.linalg.norm(point - self._tip)) > self.grasp_radius:
                return
            self.arm.grasp(body)

    def _carry_held(self, link: Any = None) -> None:
        """Put the held object at its grasp pose in the wrist frame (:meth:`PSMArm.carry
        <ssp_gym.envs.arm.PSMArm.carry>`); ``link``: the wrist link's state of this substep
        when already read."""
        self.arm.carry(link)

    #: Largest tip-to-grasp-point distance at which closing jaws take hold, metres.
    grasp_radius: ClassVar[float] = 0.004

    @property
    def grasped(self) -> bool:
        """Whether the jaws currently hold the task object."""
        return self._held_body is not None

    def _info(
        self, obs: dict[str, np.ndarray], collision: bool, tip_margin: float, tool_margin: float
    ) -> dict[str, Any]:
        info = {
            "is_success": self._is_success(obs["achieved_goal"], obs["desired_goal"]),
            "collision": bool(collision),
            "cost": 1.0 if collision else 0.0,
            "safe_margin": float(tip_margin),
            "tool_margin": float(tool_margin),
        }
        info.update(self._extra_info())
        return info

    def _draw_markers(self) -> None:
        """Goal marker (green) and task markers; visual only, drawn only when rendering."""
        self._visual_sphere(self.goal, 0.0025, (0.1, 0.85, 0.2, 0.8))

    def _visual_sphere(self, pos: np.ndarray, radius: float, rgba: tuple[float, ...]) -> int:
        vis = p.createVisualShape(
            p.GEOM_SPHERE, radius=radius, rgbaColor=list(rgba), physicsClientId=self._client
        )
        return p.createMultiBody(0.0, -1, vis, list(map(float, pos)), physicsClientId=self._client)

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass
