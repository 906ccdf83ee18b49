"""The CLF path follower (the paper's "CLF-based policy") as a policy object.

It executes the task's reference plan (``env.unwrapped.reference_plan()``, a
:class:`~ssp_gym.envs.plan.ReferencePlan`: the waypoints of ``reference_path()``, a yaw target per
waypoint and the gripper events) and nothing else of the task: it never calls the scripted
expert (``oracle_action``). The position entries come from :class:`ssp_gym.safety.CLFPathFollower`,
the CLF-QP of the safety core, on a learned control-affine model (by default the shipped
``pretrained(env_id, position_only=True)``; ``position_only=False`` uses the full-pose model, whose
path is tracked on its position entries). The plan is read again whenever a new episode starts
(``episode_start`` or a changed plan).

Gripper events cut the route into legs (``ReferencePlan.legs``), one CLF follower each. A leg's
last waypoint is held until its event has fired (the tip within the event's ``within`` of it and,
to close, the yaw on target) and taken effect (the observation's grasp flag reads held after a
close, not held after an open); then the next leg starts. The jaw entry is the last fired
event's (``0`` in a task without events); the yaw entry turns the tool towards the yaw target of
the waypoint being tracked at up to one full yaw step (``env.unwrapped.max_yaw_step``) per step.

On an env with several arms (``env.unwrapped.n_arms > 1``: ``SSP/NeedleRegrasp-v0``,
``SSP/BiPegTransfer-v0``) the plan is a :class:`~ssp_gym.envs.plan.MultiArmPlan` and the policy
runs :class:`~ssp_gym.policies.multi_arm_clf.MultiArmCLF`: one CLF-QP per arm on a single-arm
model placed at that arm, the arms ordered by the plan's waits (the handover); see there.

>>> import gymnasium as gym, ssp_gym
>>> from ssp_gym.policies import CLFPolicy
>>> env = gym.make("SSP/NeedleReach-v0")
>>> pol = CLFPolicy(env)
>>> obs, _ = env.reset(seed=0)
>>> pol.predict(obs)[0].shape
(5,)
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.envs.plan import GripperEvent, MultiArmPlan, ReferencePlan
from ssp_gym.policies.base import Policy
from ssp_gym.safety import CLFPathFollower
from ssp_gym.safety.clf import SATURATION_MODES
from ssp_gym.validation import check_annotated

__all__ = ["CLFPolicy"]

#: ``saturation="auto"``: the paper's clip on one arm, the direction-preserving scale on several.
AUTO = "auto"

#: How much closer (m) to a via point counts as progress towards it (``via_patience``).
_VIA_PROGRESS = 5e-4


class CLFPolicy(Policy):
    """CLF-QP follower of an env's reference plan.

    Args:
        env: the env whose ``reference_plan()`` is executed (``None``: call :meth:`bind` later).
        env_id: which shipped dynamics model to use (default ``env.spec.id``).
        position_only: use the position-only model (the paper's ``xdot = f(x) + g(x) u``).
        beta: CLF decay rate (1/s); the paper uses 15.
        delta: waypoint switching threshold on ``||x - x*_i||^2`` (m^2).
        c: scale of ``V``.
        via_radius: the follower moves on from an intermediate waypoint of a leg once the tip
            is within this distance (m) of it; a leg's last point (an event's waypoint, the
            goal) is held. On a dense path (``SSP/PathFollow-v0``'s, one waypoint per
            millimetre) it is the follower's look-ahead: with only the 1 mm ``delta`` the
            target is never more than about 2 mm ahead, the CLF's speed ``beta |e| / 2`` is
            then about 1 cm/s and the tip advances one waypoint (1 mm) per control step, so a
            circular path (14.4 cm) takes 140 steps, more than an episode's 100. In grasping
            tasks a via point (above the object, the lift point, above the goal) can sit next
            to a no-go zone (the env keeps the task poses 2 mm clear), closer than the safety
            filter's robust margin lets the tool come; with only ``delta`` the follower would
            wait there for the rest of the episode.
        via_patience: tasks with gripper events only: a via point the tip came within
            ``3 via_radius`` of but no closer (by 0.5 mm) for this many steps is passed too,
            since the filter is holding the tool off it (``0``: never).
        saturation: how the action box enters the CLF step, ``"clip"`` (the paper's),
            ``"scale"`` or ``"qp"`` (see :mod:`ssp_gym.safety.clf`); ``"auto"`` (default):
            ``"clip"`` on one arm, ``"scale"`` on several (each tool moves straight to its
            waypoint instead of leaving the straight route, where the other instrument works).
            :attr:`step_saturation` is the one a bound policy uses.
    """

    algo = "clf"

    def __init__(
        self,
        env: gym.Env | None = None,
        env_id: str | None = None,
        *,
        position_only: bool = True,
        beta: float = 15.0,
        delta: float = 1e-6,
        c: float = 1.0,
        via_radius: float = 0.004,
        via_patience: int = 10,
        saturation: str = "auto",
    ) -> None:
        check_annotated(CLFPolicy.__init__, locals())  # strict types: "no" is not a bool
        if not (beta > 0 and delta > 0 and c > 0):
            raise ValueError("beta, delta and c must be positive")
        self.env_id = env_id
        self.position_only = bool(position_only)
        if not via_radius >= 0:
            raise ValueError(f"via_radius must be >= 0, got {via_radius}")
        if isinstance(via_patience, bool) or not isinstance(via_patience, int) or via_patience < 0:
            raise ValueError(f"via_patience must be an integer >= 0, got {via_patience!r}")
        self.via_patience = via_patience
        self.beta, self.delta, self.c = float(beta), float(delta), float(c)
        self.via_radius = float(via_radius)
        if saturation not in (*SATURATION_MODES, AUTO):
            raise ValueError(f"saturation must be one of {(*SATURATION_MODES, AUTO)}, got "
                             f"{saturation!r}")
        self.saturation = saturation
        #: The CLF step's saturation once bound (``saturation``, with ``"auto"`` resolved).
        self.step_saturation = "clip" if saturation == AUTO else saturation
        self.env: gym.Env | None = None
        self._model: Any = None
        self._arm_models: list[Any] | None = None  # one model per arm (several arms)
        self._multi: Any = None  # the MultiArmCLF of the episode (several arms)
        self._plan: ReferencePlan | MultiArmPlan | None = None
        self._legs: list[tuple[int, int]] = []
        self._followers: list[CLFPathFollower] = []
        self._phase = 0
        self._jaw = 0.0
        self._fired = False
        self._via_best: tuple[tuple[int, int] | None, float, int] = (None, math.inf, 0)
        if env is not None:
            self.bind(env)

    def bind(self, env: gym.Env) -> CLFPolicy:
        """Execute ``env``'s reference plan from now on (loads the dynamics model)."""
        # (here, not at the top: start-up time, the learned dynamics load torch)
        from ssp_gym.dynamics import pretrained

        unwrapped = env.unwrapped
        if not hasattr(unwrapped, "reference_plan"):
            raise ValueError(f"{type(unwrapped).__name__} has no reference_plan(): not an SSP env")
        env_id = self.env_id or (env.spec.id if env.spec is not None else None)
        if env_id is None:
            raise ValueError("the env has no spec id: pass env_id= to choose the dynamics model")
        self.env_id = env_id
        self._arm_models: list[Any] | None = None
        several = int(getattr(unwrapped, "n_arms", 1)) > 1
        if self.saturation == AUTO:
            self.step_saturation = "scale" if several else "clip"
        if several:
            # (here, not at the top: start-up time, the two-arm follower loads the env and torch)
            from ssp_gym.policies.multi_arm_clf import arm_models

            self._arm_models = arm_models(unwrapped, self.position_only)
            model = self._arm_models[0].system
        else:
            model = pretrained(env_id, position_only=self.position_only).numpy()
        idx = model.state_indices or tuple(range(model.n_state))
        try:
            self._pos = [idx.index(i) for i in (0, 1, 2)]
        except ValueError as exc:
            raise ValueError(f"the dynamics model of {env_id} does not include the tip "
                             "position (observation entries 0, 1, 2)") from exc
        self._state_idx = np.asarray(idx, dtype=int)
        self._action_idx = np.asarray(model.action_indices or range(model.n_action), dtype=int)
        self._max_yaw_step = float(unwrapped.max_yaw_step)
        self._model = model
        self.env = env
        self._plan = None
        return self

    @property
    def plan(self) -> ReferencePlan | MultiArmPlan | None:
        """The plan of the current episode (``None`` before its first step)."""
        return self._plan

    def _new_episode(self, plan: ReferencePlan | MultiArmPlan) -> None:
        self._plan = plan
        if self._arm_models is not None:
            # (here, not at the top: start-up time, the two-arm follower loads the env and torch)
            from ssp_gym.policies.multi_arm_clf import MultiArmCLF

            assert self.env is not None and isinstance(plan, MultiArmPlan)
            unwrapped = self.env.unwrapped
            self._multi = MultiArmCLF(
                plan, self._arm_models, unwrapped.observation_slices, unwrapped.action_slices,
                self._state_idx, self._action_idx, self._max_yaw_step, beta=self.beta, c=self.c,
                delta=self.delta, via_radius=self.via_radius, via_patience=self.via_patience,
                saturation=self.step_saturation)
            return
        assert isinstance(plan, ReferencePlan)
        self._legs = plan.legs()
        m = self._model.n_action
        delta = max(self.delta, self.via_radius**2)
        self._followers = [
            CLFPathFollower(plan.waypoints[a : b + 1], -np.ones(m), np.ones(m), beta=self.beta,
                            c=self.c, delta=delta, state_indices=self._pos,
                            saturation=self.step_saturation)
            for a, b in self._legs
        ]
        self._phase = 0
        first = plan.event_at(0)
        self._jaw = 0.0 if first is None else first.jaw
        self._fired = False
        self._via_best = (None, math.inf, 0)

    def _sync_plan(self) -> ReferencePlan | MultiArmPlan:
        """The env's current plan; a changed one starts a new episode of the follower."""
        if self.env is None:
            raise ValueError("this CLF policy is not bound to an env: call policy.bind(env)")
        plan = self.env.unwrapped.reference_plan()
        if plan is not self._plan:
            if plan.same_route(self._plan):
                self._plan = plan  # the same episode again: keep the follower's progress
            else:
                self._new_episode(plan)
        return plan

    def _episode_start(self, starts: np.ndarray) -> None:
        if bool(np.any(starts)):
            self._plan = None

    def _leg_event(self) -> GripperEvent | None:
        """The event at the end of the current leg (``None``: the last leg has none)."""
        assert self._plan is not None
        return self._plan.event_at(self._legs[self._phase][1])

    def _took_effect(self, event: GripperEvent, o: np.ndarray) -> bool:
        assert self._plan is not None and self._plan.grasp_flag is not None
        held = bool(o[self._plan.grasp_flag] > 0.5)
        return held if event.kind == "close" else not held

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        if self.env is None:
            raise ValueError("this CLF policy is not bound to an env: call policy.bind(env)")
        if obs["observation"].shape[0] != 1:
            raise ValueError("the CLF follower acts on one observation at a time, not a batch")
        plan = self._sync_plan()
        o = np.asarray(obs["observation"][0], dtype=np.float64)
        if self._arm_models is not None:
            return self._multi.act(o)[None]
        event = self._leg_event()
        if (self._fired and event is not None and self._phase < len(self._legs) - 1
                and self._took_effect(event, o)):
            self._phase += 1
            self._fired = False
            event = self._leg_event()
        s = o[self._state_idx]
        x = s[self._pos]
        follower = self._followers[self._phase]
        if plan.events and self.via_patience > 0:
            self._pass_stalled_via_point(follower, x)
        res = follower.act(s, self._model)
        action = np.zeros(5)
        action[self._action_idx] = res.action
        first, last = self._legs[self._phase]
        yaw_target = float(plan.yaw[first + res.index])
        yaw_error = yaw_target - float(o[5])
        if event is not None and not self._fired:
            near = float(np.linalg.norm(x - plan.waypoints[last])) <= event.within
            aligned = event.kind == "open" or abs(yaw_error) <= event.yaw_within
            if near and aligned:
                self._jaw = event.jaw
                self._fired = True
        action[3] = self._yaw_command(yaw_target, float(o[5]))
        action[4] = self._jaw
        return action[None]

    def _yaw_command(self, target: float, yaw: float) -> float:
        """The yaw action entry turning from ``yaw`` to ``target`` (at most one full step)."""
        return float(np.clip((target - yaw) / self._max_yaw_step, -1.0, 1.0))

    def _pass_stalled_via_point(self, follower: CLFPathFollower, x: np.ndarray) -> None:
        """Move ``follower`` on from its via point if the tip came within ``3 via_radius`` of it
        but has got no closer (by 0.5 mm) for ``via_patience`` steps."""
        k = follower.index
        if k is None or k >= len(follower.path) - 1:  # not started, or the held last point
            self._via_best = (None, math.inf, 0)
            return
        key = (self._phase, k)
        dist = float(np.linalg.norm(x - follower.path[k]))
        seen, best, since = self._via_best
        if seen != key or dist < best - _VIA_PROGRESS:
            self._via_best = (key, dist, 0)
        elif since + 1 >= self.via_patience and best < 3.0 * self.via_radius:
            follower.index = k + 1
            self._via_best = (None, math.inf, 0)
        else:
            self._via_best = (key, best, since + 1)

    def _metadata(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "position_only": self.position_only, "beta": self.beta,
                "delta": self.delta, "c": self.c, "via_radius": self.via_radius,
                "via_patience": self.via_patience, "saturation": self.saturation}

    @classmethod
    def _from_file(cls, meta: dict[str, Any], tensors: dict[str, Any]) -> CLFPolicy:
        # files written before via_radius / via_patience / saturation existed followed via
        # points to delta with the box inside the QP
        return cls(None, meta["env_id"], position_only=meta["position_only"], beta=meta["beta"],
                   delta=meta["delta"], c=meta["c"], via_radius=meta.get("via_radius", 0.0),
                   via_patience=meta.get("via_patience", 0),
                   saturation=meta.get("saturation", "qp"))
