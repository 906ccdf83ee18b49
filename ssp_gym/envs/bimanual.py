"""The two-arm PSM base environment: ``psm1`` and ``psm2`` facing each other over the tray.

A :class:`BimanualPSMEnv` is a :class:`~ssp_gym.envs.psm_env.PSMEnv` with two
:class:`~ssp_gym.envs.arm.PSMArm`: the same servo model, zones, goal-dict API, scaling and
rendering, and the same hooks for the task files (:mod:`ssp_gym.envs.tasks.needle_regrasp`,
:mod:`ssp_gym.envs.tasks.bi_peg_transfer`), which say only what differs.

Scene (as SurRoL's bimanual scenes, PSM1 and PSM2 on opposite sides of the tray): PSM1's remote
centre of motion at ``RCM1 = (0, +5, 20) cm``, PSM2's at ``RCM2 = (0, -5, 20) cm`` (ports 10 cm
apart); each arm's position target is clipped to its own half of the workspace
(``WORKSPACE1`` with ``y >= -1 cm``, ``WORKSPACE2`` with ``y <= +1 cm``, as SurRoL's
``WORKSPACE_LIMITS1`` / ``WORKSPACE_LIMITS2``), the halves overlapping in a 2 cm band around the
midline ``y = 0`` where the handover happens.

Layout (arm 1 first everywhere):

* ``action`` (10): ``[dx, dy, dz, dyaw, jaw]`` of ``psm1`` then of ``psm2``, each scaled as in
  the single-arm envs (``max_position_step``, ``max_yaw_step``; jaw ``-1`` closed, ``+1`` open);
  ``action_slices`` says which entries each arm reads.
* ``observation`` (26): ``[x, y, z, roll, pitch, yaw, jaw]`` of ``psm1`` (0:7), the same of
  ``psm2`` (7:14), then the task features: the object position (14:17), its yaw (17), ``psm1``'s
  grasp point on it relative to ``psm1``'s tip (18:21), the same for ``psm2`` (21:24), held by
  ``psm1`` (24) and held by ``psm2`` (25), as 0 / 1.
* ``achieved_goal`` (5): the object position and the two held flags; ``desired_goal`` (5): the
  goal position and the flags the task wants (NeedleRegrasp ``(0, 1)``: held by ``psm2``
  alone; BiPegTransfer ``(0, 0)``: placed and let go). ``compute_reward`` is ``0`` when the
  position test passes and both flags agree, else ``-1`` (vectorised; HER relabels with the
  achieved flags as well).

Grasping. Each arm has its own grasp point on the object (the task's); closing jaws
(``jaw < 0``) within ``grasp_radius`` of it take hold, opening jaws (``jaw > 0``) let go, as in
the single-arm envs. Both arms may hold the object at once (the handover). The object is a
rigid attachment to the wrist of the arm that took hold *first* (the carrier); the other
arm's hold lasts only while its tip stays within ``grasp_radius`` of its grasp point (checked
after every control step, before the jaw commands): otherwise it slips off. When the carrier
lets go while the other arm holds, the object stays where it is and the other arm carries it
from there (its hold recorded at that moment); when the only holder lets go, it falls. Jaw
commands are applied in arm order after each step, so a step in which ``psm2`` closes and
``psm1`` opens hands over without a drop.

Instrument clash. Each instrument is a chain of three capsules along its axis: the shaft from
its remote centre of motion to the wrist-pitch point (radius ``SHAFT_RADIUS``), the wrist to
the wrist-yaw point (``WRIST_RADIUS``) and the jaws to the tip (``JAW_RADIUS``); the radii
contain the drawn instrument. At every physics substep the env takes the exact chains from the
simulator's link frames and the exact distance of every segment pair
(:func:`ssp_gym.safety.capsules.capsule_margin_values`; pure geometry, shared with the safety
layer's instrument barrier so both use one tested implementation). The *instrument margin* is the
smallest ``distance - r_a - r_b - instrument_clearance`` over the pairs and substeps of the
step; a negative one is a clash. **Exemption**: during a control step that starts with both
arms holding the same object, the four pairs among the two arms' wrist and jaw capsules are not
checked (the jaws are on one object by design); the pairs with a shaft are checked always.

Zones are checked at every substep over the 5 checked tool points of **both** arms, as in
the single-arm envs. ``info`` holds, for the control step just taken:

* ``collision`` -- a zone hit (``zone_collision``) or a clash (``clash``); ``cost`` 1.0 then;
* ``zone_collision`` -- some checked point of either arm was inside a zone at some substep;
* ``clash`` -- the instrument margin was negative at some substep;
* ``instrument_margin`` -- the instrument margin (metres, see above);
* ``safe_margin`` -- the smallest signed distance of either tool tip to any zone (metres);
* ``tool_margin`` -- the same over all checked points of both arms; ``arm_tool_margins`` (2,)
  per arm;
* ``grasped`` (2,) -- held by ``psm1``, by ``psm2``; ``handover_exempt`` -- whether the
  exemption applied to this step; ``is_success``.

Reference plan. ``reference_plan()`` is a :class:`~ssp_gym.envs.plan.MultiArmPlan`: the scripted
expert's route, yaw and jaw events per arm (a :class:`~ssp_gym.envs.plan.ReferencePlan` each,
``grasp_flag`` that arm's held flag, :attr:`BimanualPSMEnv.held_entries`) and the waits that order
the handover (the holding arm opens only once the other is done closing on the object, the other
carries it away only once the first is done letting go); ``reference_path(arm)`` is one arm's
waypoints, ``reference_path()`` both, padded to one length. The CLF follower
(:class:`~ssp_gym.policies.CLFPolicy`) executes it.

The safety-layer contract is :class:`ssp_gym.safety.protocols.MultiArmSafetyEnv` (per-arm
workspaces, tool-point geometry, instrument geometry and exemption). A bimanual env does *not*
offer the single-arm :class:`~ssp_gym.safety.protocols.SafetyEnv` names (``workspace_low``,
``tool_point_offsets``, ..., and ``yaw_limit``): a single-arm filter would read one arm and leave
the other unfiltered, so those names raise :class:`AttributeError` and say what to use instead.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pybullet as p
from gymnasium import spaces

from ssp_gym.envs import kinematics as kin
from ssp_gym.envs import scene
from ssp_gym.envs.arm import PSMArm
from ssp_gym.envs.episode_zones import substep_times
from ssp_gym.envs.plan import MultiArmPlan
from ssp_gym.envs.psm_env import OBS_BOUND, ZONE_CLEARANCE, PSMEnv
from ssp_gym.envs.render import CAMERA_TARGET, Camera
from ssp_gym.envs.tool import (
    tool_column,
    tool_point_geometry,
    tool_points_from_frames,
    zone_margins,
)
from ssp_gym.envs.zones import draw_zones, move_drawn_zones, validate_zones
from ssp_gym.safety.capsules import capsule_margin_values
from ssp_gym.validation import check_real

__all__ = [
    "INSTRUMENT_CLEARANCE",
    "INSTRUMENT_RADII",
    "RCM1",
    "RCM2",
    "WORKSPACE1",
    "WORKSPACE2",
    "BimanualPSMEnv",
]

#: Remote centres of motion of ``psm1`` and ``psm2`` (world, metres).
RCM1 = np.array([0.0, 0.05, 0.2])
RCM2 = np.array([0.0, -0.05, 0.2])
#: Each arm's position box ``(low, high)``: its half of the workspace and a 1 cm band beyond
#: the midline (the handover region), metres.
WORKSPACE1 = (np.array([-0.05, -0.01, 0.0]), np.array([0.05, 0.05, 0.07]))
WORKSPACE2 = (np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.01, 0.07]))
#: Capsule radii (metres) of the shaft, the wrist and the jaws: the drawn shaft (4.2 mm), the
#: circumradius of the wrist clevis' 5 x 4 mm section and of the closed jaws' 2.4 x 3 mm section.
SHAFT_RADIUS = 0.0042
WRIST_RADIUS = 0.0032
JAW_RADIUS = 0.0019
INSTRUMENT_RADII = np.array([SHAFT_RADIUS, WRIST_RADIUS, JAW_RADIUS])
#: Default gap the instruments must keep (``instrument_clearance=``), metres.
INSTRUMENT_CLEARANCE = 0.002
#: The tool's yaw axis (DH frame 6's z axis) at yaw 0, horizontal (the tool points down).
_YAW_AXIS = (kin.R_DOWN @ kin.R_6_TIP.T)[:, 2]
#: Extra clearance (metres) the zones keep from each arm's modelled tool points at the task's
#: poses: the safety layer's default guard band (1 mm) and the cylinder barrier's smoothing
#: near its rim (under 1 mm), so that a filtered episode starts outside the guard band.
FILTER_START_SLACK = 0.002
#: Largest accepted ``instrument_clearance``: more would make the handover impossible.
MAX_INSTRUMENT_CLEARANCE = 0.005
#: Capsule pairs exempt while both arms hold the same object: wrist and jaws of each arm.
HANDOVER_EXEMPT = np.array([[False, False, False], [False, True, True], [False, True, True]])
#: The rendered view: both arms side by side, the handover region in the middle.
CAMERA_VIEW = {"target": (0.0, 0.0, 0.035), "distance": 0.17, "yaw": 60.0, "pitch": -30.0}


def _no_single_arm(name: str, instead: str) -> property:
    """A property that is absent (``AttributeError``): the single-arm contract name ``name``
    has no meaning for two arms; the message names the per-arm replacement."""

    def absent(self: Any) -> Any:
        raise AttributeError(
            f"{type(self).__name__} has two arms: {name} is a single-arm name "
            f"(ssp_gym.safety.SafetyEnv); use {instead} (ssp_gym.safety.MultiArmSafetyEnv)")

    return property(absent, doc=f"Not available with two arms: use {instead}.")


class BimanualPSMEnv(PSMEnv):
    """Base class of the two-arm SSP tasks (see the module docstring).

    Args:
        instrument_clearance: the gap (metres, in ``[0, MAX_INSTRUMENT_CLEARANCE]``) the two
            instruments' capsules must keep; a smaller one is a clash.
        **kwargs: see :class:`~ssp_gym.envs.psm_env.PSMEnv` (``nogo=``, ``render_mode=``,
            ``control_dt=``, ...); the default zones sit on the task's handover route.
    """

    #: Number of arms, their names, the action and observation entries of each.
    n_arms: ClassVar[int] = 2
    arm_names: ClassVar[tuple[str, ...]] = ("psm1", "psm2")
    action_slices: ClassVar[tuple[slice, ...]] = (slice(0, 5), slice(5, 10))
    observation_slices: ClassVar[tuple[slice, ...]] = (slice(0, 7), slice(7, 14))
    task_obs_dim: ClassVar[int] = 12
    has_grasp: ClassVar[bool] = True
    #: The observation entries of the held flags of ``psm1`` and ``psm2`` (each arm's plan's
    #: ``grasp_flag``).
    held_entries: ClassVar[tuple[int, ...]] = (24, 25)
    #: The held flags ``(psm1, psm2)`` the desired goal asks for.
    desired_holders: ClassVar[tuple[float, float]] = (0.0, 0.0)
    #: No behaviour frame (yet) for two arms: the behavioural tube in a task frame measures one
    #: tool pose (:meth:`behaviour_frame`).
    behaviour_phases: ClassVar[tuple[str, ...]] = ()

    def __init__(self, instrument_clearance: float = INSTRUMENT_CLEARANCE, **kwargs: Any) -> None:
        self.instrument_clearance = check_real(
            "instrument_clearance", instrument_clearance, low=0.0,
            high=MAX_INSTRUMENT_CLEARANCE,
            why="metres of gap between the instruments' capsules; more leaves no room for the "
                "handover")
        super().__init__(**kwargs)
        self.arms = (PSMArm(RCM1, "psm1"), PSMArm(RCM2, "psm2"))
        self.arm = self.arms[0]  # what single-arm code reads as ``arm``: psm1
        self._workspaces = (WORKSPACE1, WORKSPACE2)
        self._camera = Camera(self.render_width, self.render_height, **CAMERA_VIEW)
        obs_dim = 7 * self.n_arms + self.task_obs_dim
        goal_space = spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(5,), dtype=np.float64)
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(obs_dim,), dtype=np.float64),
            "achieved_goal": goal_space,
            "desired_goal": goal_space,
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(5 * self.n_arms,), dtype=np.float32)
        self.start_positions = (np.zeros(3), np.zeros(3))
        self.start_yaws = (0.0, 0.0)
        self._carrier: int | None = None
        self._report: dict[str, Any] | None = None

    def behaviour_frame(self, obs: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Not defined for two arms (:attr:`behaviour_phases` is empty): the behavioural
        tube's task frame measures one tool pose from one anchor.

        Raises:
            NotImplementedError: always.
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no behaviour frame (two arms): the behavioural tube in "
            "a task frame measures one tool pose")

    # ------------------------------------------------------------------ task hooks
    def _arm_tool_poses(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Per arm, the tip positions the task needs it at: the zones must leave room for the
        whole checked tool there (with that arm's shaft tilt)."""
        raise NotImplementedError

    def _start_jaws(self) -> tuple[float, float]:
        """Jaw openings (rad) of the two arms at reset (default: both open)."""
        return kin.JAW_UPPER, kin.JAW_UPPER

    def _after_build(self) -> None:
        """Task set-up once the arms are placed (e.g. an object already held)."""

    def _read_object(self) -> None:
        """Read the task object's pose from the simulator (before every observation)."""

    def _object_pose(self) -> tuple[np.ndarray, float]:
        """The task object's position and yaw, as last read."""
        raise NotImplementedError

    def _arm_grasp_point(self, arm: int) -> np.ndarray:
        """Where the jaws of arm ``arm`` (0 or 1) must be to grasp the task object."""
        raise NotImplementedError

    def _position_reached(self, achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        """The position part of the success test, vectorised (default: within
        ``distance_threshold``)."""
        return np.linalg.norm(achieved - desired, axis=-1) <= self.distance_threshold

    def _make_reference_plan(self) -> MultiArmPlan:
        """The task's :class:`~ssp_gym.envs.plan.MultiArmPlan`: each arm's route, yaw and jaw
        events, and the waits of the handover (the tasks say what they read)."""
        raise NotImplementedError

    def reference_plan(self) -> MultiArmPlan:
        """This episode's :class:`~ssp_gym.envs.plan.MultiArmPlan` (one
        :class:`~ssp_gym.envs.plan.ReferencePlan` per arm, ``grasp_flag`` the arm's entry of
        :attr:`held_entries`, and the handover's :class:`~ssp_gym.envs.plan.ArmWait` s); the
        same object until the next reset."""
        plan = super().reference_plan()
        assert isinstance(plan, MultiArmPlan)
        return plan

    def reference_path(self, arm: int | None = None) -> np.ndarray:
        """The expert's tip route of arm ``arm`` ``(K_arm, 3)`` (world, metres); without
        ``arm`` every arm's as one ``(n_arms, K, 3)`` array, a shorter route padded with its
        last waypoint (:meth:`~ssp_gym.envs.plan.MultiArmPlan.padded_waypoints`). The order in
        which the arms pass their waypoints (the handover) is in :meth:`reference_plan`."""
        plan = self.reference_plan()
        if arm is None:
            return plan.padded_waypoints()
        return np.array(plan.arms[self._arm_index(arm)].waypoints)

    # ------------------------------------------------------------------ goal-dict API
    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray,
                       info: Any) -> np.ndarray:
        """Sparse reward, vectorised over leading batch dimensions: ``0`` when the position
        test passes and both held flags agree with the desired ones, else ``-1``."""
        ag = np.asarray(achieved_goal, dtype=np.float64)
        dg = np.asarray(desired_goal, dtype=np.float64)
        holders = np.all(np.abs(ag[..., 3:5] - dg[..., 3:5]) < 0.5, axis=-1)
        ok = np.asarray(self._position_reached(ag[..., :3], dg[..., :3]) & holders)
        return ok.astype(np.float64) - 1.0

    def _robot_obs(self) -> np.ndarray:
        return np.concatenate([np.concatenate((a.tip, a.rpy, (a.jaw,))) for a in self.arms])

    def _held(self) -> np.ndarray:
        body = self._graspable_body()
        return np.array([float(body is not None and a.held_body == body) for a in self.arms])

    def _task_obs(self) -> np.ndarray:
        pos, yaw = self._object_pose()
        return np.concatenate((pos, (yaw,), self._arm_grasp_point(0) - self.arms[0].tip,
                               self._arm_grasp_point(1) - self.arms[1].tip, self._held()))

    def _achieved_goal(self) -> np.ndarray:
        return np.concatenate((self._object_pose()[0], self._held()))

    def _get_obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": np.concatenate((self._robot_obs(), self._task_obs())),
            "achieved_goal": self._achieved_goal(),
            "desired_goal": np.concatenate((self.goal, self.desired_holders)),
        }

    @property
    def grasped(self) -> bool:
        """Whether either arm holds the task object (:attr:`arm_grasped` says which)."""
        return bool(self._held().any())

    @property
    def arm_grasped(self) -> tuple[bool, bool]:
        """Whether ``psm1`` and ``psm2`` hold the task object."""
        h = self._held()
        return bool(h[0]), bool(h[1])

    # ------------------------------------------------------------------ simulation
    def _check_action(self, action: np.ndarray) -> np.ndarray:
        if np.iscomplexobj(action):
            raise ValueError(f"action must be real numbers, got a complex array {action!r}")
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be an array of 10 numbers (psm1's [dx, dy, dz, dyaw, "
                             f"jaw], then psm2's), got {action!r}") from exc
        if a.shape != (5 * self.n_arms,):
            raise ValueError(f"action must have shape (10,) = psm1's [dx, dy, dz, dyaw, jaw] then "
                             f"psm2's, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite (no NaN or inf), got {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _validate_zones(self, zones: list[Any]) -> None:
        """Raise :class:`ValueError` unless the zones keep clear of the protected points and of
        each arm's whole checked tool at every pose the task needs it at, as the safety layer
        models it too: every checked tool point's ball of :meth:`arm_tool_point_geometry`
        (the tip-position model a filter over both arms uses, valid for every yaw) kept
        ``ZONE_CLEARANCE + FILTER_START_SLACK`` clear, so that a filtered episode never starts
        inside the filter's guard band."""
        validate_zones(zones, self._protected_points(), margin=ZONE_CLEARANCE)
        for i, (arm, poses) in enumerate(zip(self.arms, self._arm_tool_poses(), strict=True)):
            geo = self.arm_tool_point_geometry(i)
            for name, point in poses.items():
                for height, above, slack in tool_column(point, arm.rcm):
                    validate_zones(
                        zones, {f"{arm.name} tool {height * 1e3:.0f} mm above the {name}": above},
                        margin=ZONE_CLEARANCE + slack)
                v = geo["pivot"] - point
                lean = 0.5 * (np.array([0.0, 0.0, 1.0]) + v / np.linalg.norm(v))
                for k in range(geo["base"].shape[0]):
                    modelled = point + geo["base"][k] + geo["lever"][k] * lean
                    validate_zones(zones, {f"{arm.name}'s modelled tool point {k} at the {name}":
                                           modelled},
                                   margin=ZONE_CLEARANCE + FILTER_START_SLACK
                                   + float(geo["radius"][k]))

    def _build_simulation(self) -> None:
        cid = self._client
        self._zone_bodies = []
        self._carrier = None
        self._report = None
        gui = self.render_mode == "human"
        robot1, self._tray = scene.reset_world(cid, self.physics_dt, self.arms[0].rcm, gui)
        robot2 = scene.load_arm(cid, self.arms[1].rcm)
        self._build_task_scene()
        for arm, robot, start, yaw, jaw in zip(self.arms, (robot1, robot2), self.start_positions,
                                               self.start_yaws, self._start_jaws(), strict=True):
            arm.place(cid, robot, arm.kinematics.ik(start, yaw), jaw, self._position_gain)
        self._after_build()
        if self.render_mode is not None:
            self._draw_markers()
            self._zone_bodies = draw_zones(self.zones, cid)
        if gui:
            scene.show(cid, CAMERA_TARGET)

    def _read_state(self) -> None:
        for arm in self.arms:
            arm.read_state()
        self._read_object()

    def _tool_points_now(self) -> np.ndarray:
        """The checked tool points of both arms ``(10, 3)``, ``psm1``'s 5 first."""
        return np.concatenate([a.tool_points() for a in self.arms])

    def tool_points(self) -> np.ndarray:
        """World positions ``(2, 5, 3)`` of each arm's checked tool points now (the order of
        :meth:`PSMEnv.tool_points <ssp_gym.envs.psm_env.PSMEnv.tool_points>`)."""
        return self._tool_points_now().reshape(self.n_arms, 5, 3)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool,
                                                  dict[str, Any]]:
        """Apply ``action`` (10: ``psm1`` then ``psm2``) for one control period: both arms'
        servo targets, the physics substeps with zone and clash checks over both arms, then
        the jaw commands (see the module docstring)."""
        a = self._check_action(action)
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        for arm, sl, (low, high) in zip(self.arms, self.action_slices, self._workspaces,
                                        strict=True):
            u = a[sl]
            q_target = arm.servo_target(self.max_position_step * u[:3], self.max_yaw_step * u[3],
                                        low, high)
            arm.jaw_target = kin.JAW_LOWER + 0.5 * (u[4] + 1.0) * (kin.JAW_UPPER - kin.JAW_LOWER)
            arm.command(q_target, arm.jaw_target)
        exempt = self._handover_exempt()
        carrier = self._carrier
        n = self.physics_substeps
        frames = np.empty((n, self.n_arms, 10))
        times = substep_times(self._substeps_done, n, self.physics_dt)
        zone_set = self._zone_set  # moving zones: placed (and drawn) at every substep's time
        drawn = zone_set.centers(times) if zone_set.moving and self._zone_bodies else None
        for k in range(n):
            p.stepSimulation(physicsClientId=self._client)
            if drawn is not None:
                move_drawn_zones(self._zone_bodies, zone_set.anchored, drawn[:, k], self._client)
            for i, arm in enumerate(self.arms):
                row, wrist = arm.link_frames()
                frames[k, i] = row
                if i == carrier:
                    arm.carry(wrist)
        self._substeps_done += n
        points = tool_points_from_frames(frames.reshape(-1, 10)).reshape(n, self.n_arms, 5, 3)
        report = self._margins(points, exempt, times)
        self._read_state()
        self._update_grasps(a)
        self._after_step()
        self._elapsed_steps += 1
        self._report = report
        collision = report["zone_collision"] or report["clash"]
        obs = self._get_obs()
        info = self._info(obs, collision, report["tip_margin"], report["tool_margin"])
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        return obs, reward, bool(collision and self.terminate_on_collision), False, info

    def _margins(self, points: np.ndarray, exempt: bool,
                 times: np.ndarray | None = None) -> dict[str, Any]:
        """Zone and instrument margins of tool points ``(n, 2, 5, 3)`` (``n`` substeps, at the
        episode ``times`` ``(n,)``: where moving zones are then; default: the zones now)."""
        if times is None:
            arm_margins = [zone_margins(self.zones, points[:, i].reshape(-1, 3))
                           for i in range(self.n_arms)]
        else:
            arm_margins = [self._zone_set.margins(points[:, i].reshape(-1, 3), times)
                           for i in range(self.n_arms)]
        chains = self._chains(points)
        values = capsule_margin_values(chains[:, 0], INSTRUMENT_RADII, chains[:, 1],
                                       INSTRUMENT_RADII, self.instrument_clearance,
                                       HANDOVER_EXEMPT if exempt else None)
        instrument = float(values.min())
        tool = min(m[1] for m in arm_margins)
        return {
            "tip_margin": min(m[0] for m in arm_margins),
            "tool_margin": tool,
            "arm_tool_margins": np.array([m[1] for m in arm_margins]),
            "instrument_margin": instrument,
            "zone_collision": bool(tool < 0.0),
            "clash": bool(instrument < 0.0),
            "handover_exempt": bool(exempt),
        }

    def _chains(self, points: np.ndarray) -> np.ndarray:
        """Capsule chains ``(n, 2, 4, 3)`` ``[rcm, wrist-pitch, wrist-yaw, tip]`` of tool points
        ``(n, 2, 5, 3)``."""
        rcms = np.broadcast_to(np.stack([a.rcm for a in self.arms])[None, :, None, :],
                               (points.shape[0], self.n_arms, 1, 3))
        return np.concatenate((rcms, points[:, :, :3]), axis=2)

    def _handover_exempt(self) -> bool:
        """Whether both arms hold the same object now (the distal pairs are then exempt)."""
        held = [a.held_body for a in self.arms]
        return held[0] is not None and held[0] == held[1]

    def _update_grasps(self, a: np.ndarray) -> None:
        """The grasp rules of the module docstring, after a control step."""
        body = self._graspable_body()
        if self._handover_exempt() and self._carrier is not None:
            other = 1 - self._carrier
            if (np.linalg.norm(self._arm_grasp_point(other) - self.arms[other].tip)
                    > self.grasp_radius):
                self.arms[other].release(drop=False)  # slipped off; the carrier keeps it
        for i, (arm, sl) in enumerate(zip(self.arms, self.action_slices, strict=True)):
            jaw = float(a[sl][4])
            other = self.arms[1 - i]
            if jaw > 0.0 and arm.held_body is not None:
                shared = other.held_body is not None and other.held_body == arm.held_body
                arm.release(drop=not shared)
                if shared and self._carrier == i:
                    other.grasp(other.held_body)  # carries it from here, as it is now
                    self._carrier = 1 - i
                elif not shared:
                    self._carrier = None
            elif jaw < 0.0 and arm.held_body is None and body is not None:
                if np.linalg.norm(self._arm_grasp_point(i) - arm.tip) <= self.grasp_radius:
                    arm.grasp(body)
                    if self._carrier is None:
                        self._carrier = i

    def _hold_at_start(self, arm: int) -> None:
        """Make arm ``arm`` hold the task object from the start (for :meth:`_after_build`)."""
        self.arms[arm].grasp(self._graspable_body())
        self._carrier = arm

    def _extra_info(self) -> dict[str, Any]:
        report = self._report if self._report is not None else self._margins_now()
        return {
            "zone_collision": report["zone_collision"],
            "clash": report["clash"],
            "instrument_margin": report["instrument_margin"],
            "arm_tool_margins": report["arm_tool_margins"].copy(),
            "handover_exempt": report["handover_exempt"],
            "grasped": self._held().astype(bool),
        }

    def _margins_now(self) -> dict[str, Any]:
        return self._margins(self.tool_points()[None], self._handover_exempt())

    # ------------------------------------------------------------------ safety-layer contract
    # (ssp_gym.safety.protocols.MultiArmSafetyEnv)
    workspace_low = _no_single_arm("workspace_low", "arm_workspace(arm)")
    workspace_high = _no_single_arm("workspace_high", "arm_workspace(arm)")
    tool_point_offsets = _no_single_arm("tool_point_offsets", "arm_tool_point_offsets(arm)")
    tool_point_geometry = _no_single_arm("tool_point_geometry", "arm_tool_point_geometry(arm)")

    @property
    def yaw_limit(self) -> float:
        """Absent (``AttributeError``), as the names above: a single-arm yaw-clip filter
        (:class:`~ssp_gym.safety.protocols.YawLimitedEnv`) would keep only ``psm1``'s yaw."""
        raise AttributeError(
            f"{type(self).__name__} has two arms: yaw_limit is a single-arm name "
            "(ssp_gym.safety.YawLimitedEnv); each arm's yaw target is clipped to "
            "+-ssp_gym.envs.arm.YAW_LIMIT (observation entries 5 and 12)")

    def _arm_index(self, arm: int) -> int:
        if isinstance(arm, bool) or not isinstance(arm, (int, np.integer)) or \
                not 0 <= arm < self.n_arms:
            raise ValueError(f"arm must be an arm index in [0, {self.n_arms - 1}] "
                             f"({', '.join(self.arm_names)}), got {arm!r}")
        return int(arm)

    def arm_workspace(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """Corners ``(low, high)`` of the box arm ``arm``'s position target is clipped to."""
        low, high = self._workspaces[self._arm_index(arm)]
        return low.copy(), high.copy()

    def arm_tool_point_offsets(self, arm: int) -> np.ndarray:
        """Arm ``arm``'s checked tool points relative to its tip ``(5, 3)``, now."""
        i = self._arm_index(arm)
        return self.arms[i].tool_points() - self.arms[i].tip

    def arm_tool_point_geometry(self, arm: int, pad: float = 0.001) -> dict[str, Any]:
        """How arm ``arm``'s checked tool points hang off its tip over its workspace box grown
        by ``pad`` metres and every yaw (:func:`ssp_gym.envs.tool.tool_point_geometry` with
        that arm's remote centre of motion)."""
        i = self._arm_index(arm)
        return tool_point_geometry(self.arms[i].rcm, *self._workspaces[i], pad)

    def instrument_geometry(self, arm: int) -> dict[str, Any]:
        """Arm ``arm``'s capsule chain: ``rcm (3,)`` (the shaft's fixed end), ``radii (3,)``
        (shaft, wrist, jaws, metres) and ``points`` (the indices in the checked tool points of
        the wrist-pitch point, the wrist-yaw point and the tip, the chain's other three
        points); and the kinematics that place the chain from the tip and the yaw (the
        pointing-down tool of :func:`~ssp_gym.envs.kinematics.inverse_kinematics`):
        ``tip_offset`` (wrist-yaw point above the tip), ``wrist_link`` (pitch to yaw point),
        ``yaw_axis (3,)`` (the horizontal yaw axis at yaw 0), ``yaw_entry`` (the yaw's entry in
        the arm's observation block) and ``max_yaw_step`` (rad of yaw per unit action)."""
        i = self._arm_index(arm)
        return {"rcm": self.arms[i].rcm.copy(), "radii": INSTRUMENT_RADII.copy(),
                "points": (0, 1, 2), "tip_offset": kin.TOOL_TIP_OFFSET,
                "wrist_link": kin.WRIST_LINK, "yaw_axis": _YAW_AXIS.copy(), "yaw_entry": 5,
                "max_yaw_step": self.max_yaw_step}

    def instrument_chains(self) -> np.ndarray:
        """The two capsule chains now ``(2, 4, 3)``: ``[rcm, wrist-pitch, wrist-yaw, tip]``."""
        return self._chains(self.tool_points()[None])[0]

    def instrument_exempt(self) -> np.ndarray:
        """``(3, 3)`` bool: the capsule pairs (``psm1``'s segment, ``psm2``'s) the next step does
        not check (the wrist and jaw pairs while both arms hold the same object)."""
        return HANDOVER_EXEMPT.copy() if self._handover_exempt() else np.zeros((3, 3), bool)

    def instrument_margins(self) -> np.ndarray:
        """``(3, 3)`` capsule pair margins now (metres, clearance subtracted, ``+inf`` for
        the pairs :meth:`instrument_exempt` names)."""
        chains = self.instrument_chains()
        return capsule_margin_values(chains[0], INSTRUMENT_RADII, chains[1], INSTRUMENT_RADII,
                                     self.instrument_clearance, self.instrument_exempt())
