"""The boundaries of the safety core: what it asks of a model and of an environment.

* :class:`ControlAffine`: any control-affine system ``sdot = f(s) + g(s) a`` can be filtered if
  it offers this protocol: the learned Neural ODE's fast numpy route (:mod:`ssp_gym.dynamics`)
  implements it, and so does a hand-written model such as a point mass. ``safety/`` depends
  only on this protocol, never on torch.
* :class:`SafetyEnv`: what the safety wrappers (:mod:`ssp_gym.wrappers`) may read from an
  environment: its current zones (with a version number), its checked tool points, workspace,
  control period and plant configuration. Plain data and numpy: no Gymnasium, no PyBullet.
* :class:`MultiArmSafetyEnv`: the same for an env with several arms sharing one action vector
  (the bimanual SSP tasks): which action and observation entries each arm owns, each arm's
  workspace and tool-point geometry, and the instruments' capsule geometry for the
  instrument-to-instrument barrier (:mod:`ssp_gym.safety.capsules`).
* Zones may move: :class:`MovingZonesEnv` (an optional addition to either) reports where they
  are and how fast they go every step; :func:`zone_motion_of` reads it, with a default for envs
  without it.
* :class:`BehaviourFrameEnv`: what the behavioural barrier in a task frame reads: each
  observation's anchor and phase.
* :class:`YawLimitedEnv`: an env that clips the commanded tool yaw (the PSM tasks), so that a
  filter whose model predicts the yaw can keep it off the clip.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class ControlAffine(Protocol):
    """A control-affine system ``sdot = f(s) + g(s) a`` evaluated in numpy.

    Shapes: one state ``s`` of shape ``(n,)`` gives ``f`` of shape ``(n,)`` and ``g`` of shape
    ``(n, m)``; a batch of shape ``(N, n)`` gives ``(N, n)`` and ``(N, n, m)``.
    """

    n_state: int
    n_action: int

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``f(s)`` and ``g(s)``."""
        ...

    def fg_jacobian(
        self, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return ``f, g, df/ds, dg/ds`` for one state.

        ``df/ds`` has shape ``(n, n)`` (``[i, j] = d f_i / d s_j``) and ``dg/ds`` shape
        ``(n, m, n)`` (``[i, k, j] = d g_ik / d s_j``).
        """
        ...


@runtime_checkable
class SafetyEnv(Protocol):
    """What a safety layer may ask of an environment (the env side of the contract).

    The wrappers of :mod:`ssp_gym.wrappers` read an env only through these names (on
    ``env.unwrapped``); every SSP env implements them, and any other env that does gets the
    same defaults (its zones and walls as barriers, its checked tool points, its plant checked
    against the model's). An env without them is filtered with the barriers given explicitly.

    Attributes:
        control_dt: seconds between control steps (the action is held that long).
        zones_version: a counter the env increases whenever its no-go zones are replaced (a
            reset that places new zones, ``set_nogo``); a filter rebuilds its zone barriers when
            it differs from the one it built them for, so it never enforces a stale copy. A
            zone moving by its own declared velocity or motion does *not* change it (a rebuild
            every step would cost more than the filter): its current centre and velocity are
            read every step through :func:`zone_motion_of`.
        workspace_low, workspace_high: ``(3,)`` corners of the box the env keeps the tool
            position in (metres); ``None`` when it has none.
    """

    control_dt: float
    zones_version: int
    workspace_low: np.ndarray | None
    workspace_high: np.ndarray | None

    def zone_specs(self) -> list[dict[str, Any]]:
        """The current no-go zones as ``nogo=`` dicts: ``{"type": "sphere", "center": [x, y,
        z], "radius": r}`` or ``{"type": "cylinder", "center", "axis", "radius", "length"}``,
        SI units, each zone at its current position; a moving zone's dict also holds its
        current ``"velocity"`` (m/s) and, when periodic, its ``"motion"`` (``{"amplitude",
        "period", "phase"}``, :mod:`ssp_gym.envs.motion`)."""
        ...

    def tool_point_offsets(self) -> np.ndarray:
        """``(K, 3)`` the checked tool points relative to the tool tip, at the current pose."""
        ...

    def tool_point_geometry(self) -> dict[str, np.ndarray] | None:
        """How the checked tool points hang off the tip over the whole workspace (keys ``base
        (K, 3)``, ``lever (K,)``, ``radius (K,)``, ``pivot (3,)``; see
        :func:`ssp_gym.wrappers.tool_points.tool_point_barriers`), or ``None`` when only the
        offsets at the current pose are known."""
        ...

    def plant_config(self) -> dict[str, float | int]:
        """What a dynamics model's validity depends on (``control_dt``, actuator scales, servo
        time constant, physics substeps...): a model records it when it is fitted and a filter
        compares it with the env it wraps."""
        ...


@runtime_checkable
class YawLimitedEnv(Protocol):
    """An env that clips the commanded tool yaw (optional, beside :class:`SafetyEnv`).

    The yaw is the pose's (observation entry 5, after ``[x, y, z, roll, pitch]``). A step sets
    the yaw target to the measured yaw plus ``max_yaw_step * dyaw`` (``|dyaw| <= 1``) and clips
    it to ``[-yaw_limit, yaw_limit]``; a filter whose model predicts the yaw keeps it where no
    target is clipped (:func:`ssp_gym.wrappers.zones.domain_barriers`), because a clipped step
    turns the tool less than a control-affine model predicts.

    Attributes:
        yaw_limit: the clip, rad (> 0).
        max_yaw_step: the yaw target's offset per unit action, rad per control step (> 0).
    """

    yaw_limit: float
    max_yaw_step: float


@runtime_checkable
class MultiArmSafetyEnv(Protocol):
    """What a safety layer may ask of an env with several arms driven by one action vector.

    The arms share the zones, the control period and the plant (every arm has the same servo
    and scaling, so ``plant_config()`` describes *each* arm and a single-arm model can be used
    per arm). Everything else is per arm, by index ``0 .. n_arms - 1``. Such an env does not
    offer the single-arm :class:`SafetyEnv` names (a single-arm filter would read one arm's
    geometry and leave the others unfiltered), so ``isinstance(env, SafetyEnv)`` is false.

    A filter over all arms solves one QP over the whole action: each arm's zone and workspace
    rows act on that arm's entries (``action_slices[i]``, the state read from
    ``observation[observation_slices[i]]``), and one row per capsule pair of two instruments
    (:func:`ssp_gym.safety.capsules.instrument_margins`, built from
    :meth:`arm_tool_point_geometry` and :meth:`instrument_geometry`), not exempt by
    :meth:`instrument_exempt`, couples the two arms' entries.

    Attributes:
        control_dt: seconds between control steps (the action is held that long).
        zones_version: increases whenever the zones change (as in :class:`SafetyEnv`).
        n_arms: number of arms.
        arm_names: their names (``("psm1", "psm2")``).
        action_slices: ``slice`` of the action each arm reads (``[dx, dy, dz, dyaw, jaw]``).
        observation_slices: ``slice`` of ``observation`` holding each arm's ``[x, y, z, roll,
            pitch, yaw, jaw]``.
        instrument_clearance: the gap (metres) the instruments' capsules must keep; the env
            counts a smaller one as a collision.
    """

    control_dt: float
    zones_version: int
    n_arms: int
    arm_names: tuple[str, ...]
    action_slices: tuple[slice, ...]
    observation_slices: tuple[slice, ...]
    instrument_clearance: float

    def zone_specs(self) -> list[dict[str, Any]]:
        """The current no-go zones as ``nogo=`` dicts (as :meth:`SafetyEnv.zone_specs`); every
        arm's checked tool points must stay out of all of them."""
        ...

    def plant_config(self) -> dict[str, float | int]:
        """What a dynamics model of one arm depends on (the same for every arm)."""
        ...

    def arm_workspace(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` ``(3,)`` corners of the box arm ``arm``'s tool position is kept in."""
        ...

    def arm_tool_point_offsets(self, arm: int) -> np.ndarray:
        """``(K, 3)`` arm ``arm``'s checked tool points relative to its tip, now."""
        ...

    def arm_tool_point_geometry(self, arm: int) -> dict[str, np.ndarray] | None:
        """Arm ``arm``'s tool-point geometry over its workspace (keys as
        :meth:`SafetyEnv.tool_point_geometry`), or ``None``."""
        ...

    def instrument_geometry(self, arm: int) -> dict[str, Any]:
        """Arm ``arm``'s instrument as a capsule chain: ``rcm (3,)`` (the shaft's fixed end),
        ``radii (3,)`` (shaft, wrist, jaws, metres) and ``points`` (indices, in the checked tool
        points, of the chain's wrist-pitch point, wrist-yaw point and tip); see
        :meth:`ssp_gym.safety.capsules.RCMInstrument.from_geometry`. Optionally the
        kinematics that place the chain exactly from the tip and the yaw
        (:class:`ssp_gym.safety.instruments.PSMInstrument`): ``tip_offset``, ``wrist_link``,
        ``yaw_axis (3,)``, ``yaw_entry`` (in the arm's observation block) and
        ``max_yaw_step``."""
        ...

    def instrument_exempt(self) -> np.ndarray:
        """``(S_a, S_b)`` bool: the capsule pairs (arm 0's segment, arm 1's) the env will not
        count as a clash in the next step (the jaws' and wrists' pairs while both arms hold
        the same object in a handover); a filter drops those rows."""
        ...


@runtime_checkable
class MovingZonesEnv(Protocol):
    """An env whose zones may move by themselves: an optional addition to :class:`SafetyEnv`
    (an env without it is read through :func:`zone_motion_of`'s default)."""

    def zone_motion(self) -> dict[str, Any]:
        """The current zones, in the order of ``zone_specs()``, as arrays: ``"center"`` ``(Z,
        3)`` (metres), ``"velocity"`` ``(Z, 3)`` (m/s), ``"acceleration"`` ``(Z, 3)`` (a bound
        on each zone's ``|d velocity / dt|`` per axis, m/s^2: zero for still and
        constant-velocity zones) and ``"time"`` (the env's clock, seconds). Called every
        control step by a filter with moving zones: keep it cheap (no dict per zone)."""
        ...


def zone_motion_of(env: Any) -> dict[str, Any]:
    """``env.zone_motion()`` for a :class:`MovingZonesEnv`; otherwise the same arrays from
    ``env.zone_specs()``: each spec's ``"velocity"`` (zero when absent) and, for a ``"motion"``
    (``amplitude * sin(2 pi t / period + phase)``), the acceleration bound ``|amplitude| (2 pi /
    period)^2``; ``time`` is ``nan`` (such an env has no clock to report).

    >>> class Still:
    ...     def zone_specs(self):
    ...         return [{"type": "sphere", "center": [0.0, 0.0, 0.1], "radius": 0.01}]
    >>> zone_motion_of(Still())["velocity"].tolist()
    [[0.0, 0.0, 0.0]]
    """
    if isinstance(env, MovingZonesEnv):
        return env.zone_motion()
    specs = env.zone_specs()
    z = len(specs)
    center = np.array([np.asarray(sp["center"], dtype=np.float64) for sp in specs]).reshape(z, 3)
    velocity = np.zeros((z, 3))
    acceleration = np.zeros((z, 3))
    for i, sp in enumerate(specs):
        if "velocity" in sp:
            velocity[i] = np.asarray(sp["velocity"], dtype=np.float64)
        motion = sp.get("motion")
        if motion is not None:
            omega = 2.0 * np.pi / float(motion["period"])
            acceleration[i] = np.abs(np.asarray(motion["amplitude"], dtype=np.float64)) * omega**2
    return {"time": float("nan"), "center": center, "velocity": velocity,
            "acceleration": acceleration}


@runtime_checkable
class BehaviourFrameEnv(Protocol):
    """An environment that says, per observation, what its task is about (the env side of the
    behavioural barrier in a task frame, :class:`~ssp_gym.safety.TaskFrameBarrier`).

    Attributes:
        behaviour_phases: the names of the task's phases (a phase is an index into them).
    """

    behaviour_phases: tuple[str, ...]

    def behaviour_frame(self, obs: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(anchor, phase)`` of an observation or a batch of them: ``anchor (..., P)`` the
        pose the tool is measured from (in the layout of the first ``P`` observation entries,
        the tool pose; ``0`` in an entry measures it absolutely), ``phase (...)`` integer
        indices into :attr:`behaviour_phases`. A function of ``obs`` alone, so recorded
        demonstrations are read the same way."""
        ...
