"""The CLF follower on several arms: one CLF-QP per arm, ordered by the plan's waits.

:class:`~ssp_gym.policies.CLFPolicy` runs a :class:`MultiArmCLF` when the env has several arms
(``env.unwrapped.n_arms > 1``, the bimanual tasks); its ``reference_plan()`` is then a
:class:`~ssp_gym.envs.plan.MultiArmPlan`: one :class:`~ssp_gym.envs.plan.ReferencePlan` per arm
and the :class:`~ssp_gym.envs.plan.ArmWait` s of the handover.

**One CLF per arm.** Arm ``i`` tracks its own route with ``V_i = ||c (x_i - x*_i)||^2`` on its
tip ``x_i``, one CLF row on its own position actions. Every arm's model moves only its own tip
(``g`` is block-diagonal over the arms), so the one CLF-QP over the whole action with a row per
arm, ``min ||a||^2`` s.t. ``L_f V_i + L_g V_i a + beta V_i <= 0`` for every ``i``, separates
exactly into these per-arm problems: solving them one by one *is* that QP. A single row on
``V_1 + V_2`` would be weaker: it lets one arm's error grow while the other's falls, and an arm
holding still at a wait would take part of the other's decay.

**Models.** Per arm, a single-arm model of the PSM in the arm's own place: the arms of the
bimanual scene are the single-arm PSM (same kinematics, servo and scaling: the env's
``plant_config()`` describes each arm, :class:`~ssp_gym.safety.MultiArmSafetyEnv`) moved to
their own remote centres of motion, so arm ``i``'s model is the shipped single-arm model of
:data:`ARM_MODEL_ENV_ID` (position-only or full-pose) translated by ``rcm_i - RCM``
(:class:`~ssp_gym.safety.systems.TranslatedSystem`, the offset on the position entries). Each
arm's observation ``observation[observation_slices[i]]`` and action ``action[action_slices[i]]``
have the single-arm layout (``[x, y, z, roll, pitch, yaw, jaw]``, ``[dx, dy, dz, dyaw, jaw]``),
so the model reads them as the single-arm observation and action.

**Saturation.** By default (``CLFPolicy(saturation="auto")``) each arm's min-norm action is
scaled into the action box along its own direction (``"scale"``, :mod:`ssp_gym.safety.clf`),
not clipped entry by entry (the paper's single-arm ``"clip"``): clipped, a far waypoint saturates
every large entry and the tool heads diagonally, off the straight route the expert takes, and
on NeedleRegrasp ``psm2``'s jaws then brush ``psm1``'s shaft on their way to the handover
(docs/performance.md).

**Execution.** Each arm runs its plan as the single-arm follower does (legs, gripper events,
via points passed within ``via_radius`` or after ``via_patience`` stalled steps, yaw steps, the
jaw of the last fired event), with its legs cut at its waits too and the wait rules of
:mod:`ssp_gym.envs.plan`: an event fires, and a leg ending at a wait is complete, only once the
waits there are met. Every step first moves each arm on from the legs it has completed, as long
as one does (an arm done with a leg may let another go on in the same step), then computes each
arm's action.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ssp_gym.dynamics.arms import ARM_MODEL_ENV_ID, arm_models
from ssp_gym.envs.plan import ArmWait, GripperEvent, MultiArmPlan
from ssp_gym.safety import CLFPathFollower
from ssp_gym.safety.protocols import ControlAffine

__all__ = ["ARM_MODEL_ENV_ID", "ArmProgress", "MultiArmCLF", "arm_models"]

#: How much closer (m) to a via point counts as progress towards it (``via_patience``).
_VIA_PROGRESS = 5e-4
#: The single-arm observation entries of the tip position (each arm's own block has this layout).
_TIP = (0, 1, 2)
#: The single-arm action entries of the yaw step and the jaw.
_YAW_ACTION, _JAW_ACTION = 3, 4
#: The single-arm observation entry of the tool yaw.
_YAW_OBS = 5


@dataclass
class ArmProgress:
    """Where one arm is in its plan (the followers of its legs, the current leg, its jaw)."""

    followers: list[CLFPathFollower]
    legs: list[tuple[int, int]]
    phase: int = 0
    jaw: float = 0.0
    fired: bool = False
    via_best: tuple[tuple[int, int] | None, float, int] = field(
        default_factory=lambda: (None, math.inf, 0))

    @property
    def leg_end(self) -> int:
        """The waypoint the current leg ends at."""
        return self.legs[self.phase][1]

    def completed(self, waypoint: int) -> bool:
        """Whether a leg ending at ``waypoint`` is behind the arm."""
        return any(last == waypoint for _, last in self.legs[: self.phase])


class MultiArmCLF:
    """Execute a :class:`~ssp_gym.envs.plan.MultiArmPlan` with one CLF-QP per arm (module
    docstring).

    Args:
        plan: the episode's plan.
        models: one single-arm-layout model per arm (:func:`arm_models`).
        observation_slices, action_slices: each arm's block of the observation and the action.
        state_indices, action_indices: the single-arm entries the models read and drive.
        max_yaw_step: radians of yaw per unit yaw action (the env's).
        beta, c, delta, via_radius, via_patience, saturation: as
            :class:`~ssp_gym.policies.CLFPolicy`.
    """

    def __init__(self, plan: MultiArmPlan, models: list[ControlAffine],
                 observation_slices: tuple[slice, ...], action_slices: tuple[slice, ...],
                 state_indices: np.ndarray, action_indices: np.ndarray, max_yaw_step: float, *,
                 beta: float, c: float, delta: float, via_radius: float, via_patience: int,
                 saturation: str) -> None:
        n = plan.n_arms
        if not len(models) == len(observation_slices) == len(action_slices) == n:
            raise ValueError(f"the plan has {n} arms: need as many models, observation and "
                             f"action slices, got {len(models)}, {len(observation_slices)}, "
                             f"{len(action_slices)}")
        self.plan = plan
        self.models = models
        self.obs_slices, self.act_slices = observation_slices, action_slices
        self.state_idx = np.asarray(state_indices, dtype=int)
        self.action_idx = np.asarray(action_indices, dtype=int)
        self.pos = [list(self.state_idx).index(i) for i in _TIP]
        self.max_yaw_step = float(max_yaw_step)
        self.via_patience = int(via_patience)
        self.via_radius = float(via_radius)
        self.action_dim = sum(sl.stop - sl.start for sl in action_slices)
        step_delta = max(delta, via_radius**2)
        self.arms: list[ArmProgress] = []
        for i, route in enumerate(plan.arms):
            legs = plan.legs(i)
            m = models[i].n_action
            followers = [CLFPathFollower(route.waypoints[a : b + 1], -np.ones(m), np.ones(m),
                                         beta=beta, c=c, delta=step_delta, state_indices=self.pos,
                                         saturation=saturation) for a, b in legs]
            first = route.event_at(0)
            self.arms.append(ArmProgress(followers, legs, jaw=0.0 if first is None
                                         else first.jaw))

    # ------------------------------------------------------------------ plan state
    def _event(self, i: int) -> GripperEvent | None:
        """The event at the end of arm ``i``'s current leg."""
        return self.plan.arms[i].event_at(self.arms[i].leg_end)

    def _met(self, wait: ArmWait, tips: list[np.ndarray]) -> bool:
        other = self.arms[wait.other]
        if other.completed(wait.other_waypoint):
            return True
        if wait.until == "done":
            return False
        target = self.plan.arms[wait.other].waypoints[wait.other_waypoint]
        return (other.leg_end == wait.other_waypoint
                and float(np.linalg.norm(tips[wait.other] - target)) <= wait.within)

    def _waits_met(self, i: int, tips: list[np.ndarray]) -> bool:
        return all(self._met(w, tips) for w in self.plan.waits_at(i, self.arms[i].leg_end))

    def _leg_complete(self, i: int, o: np.ndarray, tips: list[np.ndarray]) -> bool:
        arm, route = self.arms[i], self.plan.arms[i]
        event = self._event(i)
        if event is not None:
            assert route.grasp_flag is not None
            held = bool(o[route.grasp_flag] > 0.5)
            return arm.fired and (held if event.kind == "close" else not held)
        waits = self.plan.waits_at(i, arm.leg_end)
        within = min(w.within for w in waits)  # (a leg end with no event has a wait)
        near = float(np.linalg.norm(tips[i] - route.waypoints[arm.leg_end])) <= within
        return near and self._waits_met(i, tips)

    def _advance(self, o: np.ndarray, tips: list[np.ndarray]) -> None:
        """Move every arm on from the legs it has completed, until none does."""
        moved = True
        while moved:
            moved = False
            for i, arm in enumerate(self.arms):
                if arm.phase < len(arm.legs) - 1 and self._leg_complete(i, o, tips):
                    arm.phase += 1
                    arm.fired = False
                    moved = True

    # ------------------------------------------------------------------ acting
    def act(self, o: np.ndarray) -> np.ndarray:
        """The action (every arm's block) for the flat observation ``o``."""
        blocks = [o[sl] for sl in self.obs_slices]
        tips = [b[list(_TIP)] for b in blocks]
        self._advance(o, tips)
        action = np.zeros(self.action_dim)
        for i, (arm, route) in enumerate(zip(self.arms, self.plan.arms, strict=True)):
            s = blocks[i][self.state_idx]
            follower = arm.followers[arm.phase]
            if route.events and self.via_patience > 0:
                self._pass_stalled_via_point(arm, follower, tips[i])
            res = follower.act(s, self.models[i])
            a = np.zeros(self.act_slices[i].stop - self.act_slices[i].start)
            a[self.action_idx] = res.action
            first, last = arm.legs[arm.phase]
            yaw_target = float(route.yaw[first + res.index])
            yaw = float(blocks[i][_YAW_OBS])
            event = self._event(i)
            if event is not None and not arm.fired and self._waits_met(i, tips):
                near = float(np.linalg.norm(tips[i] - route.waypoints[last])) <= event.within
                aligned = event.kind == "open" or abs(yaw_target - yaw) <= event.yaw_within
                if near and aligned:
                    arm.jaw = event.jaw
                    arm.fired = True
            a[_YAW_ACTION] = float(np.clip((yaw_target - yaw) / self.max_yaw_step, -1.0, 1.0))
            a[_JAW_ACTION] = arm.jaw
            action[self.act_slices[i]] = a
        return action

    def _pass_stalled_via_point(self, arm: ArmProgress, follower: CLFPathFollower,
                                x: np.ndarray) -> None:
        """As :meth:`CLFPolicy._pass_stalled_via_point <ssp_gym.policies.CLFPolicy>`: pass a
        via point the tip came within ``3 via_radius`` of but got no closer to (by 0.5 mm) for
        ``via_patience`` steps."""
        k = follower.index
        if k is None or k >= len(follower.path) - 1:
            arm.via_best = (None, math.inf, 0)
            return
        key = (arm.phase, k)
        dist = float(np.linalg.norm(x - follower.path[k]))
        seen, best, since = arm.via_best
        if seen != key or dist < best - _VIA_PROGRESS:
            arm.via_best = (key, dist, 0)
        elif since + 1 >= self.via_patience and best < 3.0 * self.via_radius:
            follower.index = k + 1
            arm.via_best = (None, math.inf, 0)
        else:
            arm.via_best = (key, best, since + 1)
