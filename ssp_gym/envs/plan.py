"""A task's reference plan: the waypoints a path follower tracks, its gripper events and yaw.

:meth:`ssp_gym.envs.psm_env.PSMEnv.reference_plan` returns a :class:`ReferencePlan`. It is what a
policy without access to the scripted expert needs to do a task by path following: the route
(the same waypoints as ``reference_path()``), the yaw the tool should hold on the way to each
waypoint, and when to open or close the jaws. Every task builds its plan at reset from what the
policy sees in the first observation (tool start, object pose, goal) and the task's fixed
geometry; the task classes say exactly what they read.

How a follower executes a plan (:class:`~ssp_gym.policies.CLFPolicy` does this): the events cut
the route into *legs*; each leg ends at an event's waypoint, which the follower holds until the
event has fired and taken effect. An event fires once the tool tip is within ``within`` metres
of its waypoint (and, for ``"close"``, the yaw within ``yaw_within`` of the leg's yaw target);
the jaw command is then ``+1`` (``"open"``) or ``-1`` (``"close"``) until the next event. It has
taken effect when the observation's grasp flag (``ReferencePlan.grasp_flag``) reads held after a
close or not held after an open. An event at waypoint 0 is the jaw setting from the start.

Several arms (:class:`MultiArmPlan`, the bimanual tasks' ``reference_plan()``): one
:class:`ReferencePlan` per arm, executed side by side, and :class:`ArmWait` s that make one arm
hold a waypoint until another arm has got somewhere in its own plan (the handover: the arm
holding the object opens only once the other has closed on it; the other carries it away only
once the first has let go). A wait cuts its arm's route into legs too. A leg ending at a
waypoint with waits is complete only once they are met; an event there fires only once they
are met (then, as above, the leg is complete once the event has taken effect); a leg ending at a
waypoint with waits and no event is complete once they are met and the arm's tip is within the
waits' ``within`` of the waypoint.

>>> import numpy as np
>>> plan = ReferencePlan(np.zeros((3, 3)), np.zeros(3),
...                      (GripperEvent(0, "open"), GripperEvent(1, "close")), grasp_flag=-1)
>>> plan.legs()
[(0, 1), (1, 2)]
>>> plan.events[1].jaw
-1.0
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["EVENT_KINDS", "WAIT_KINDS", "ArmWait", "GripperEvent", "MultiArmPlan",
           "ReferencePlan"]

#: What a gripper event does, and the jaw action entry it sets.
EVENT_KINDS: dict[str, float] = {"open": 1.0, "close": -1.0}
#: What an :class:`ArmWait` waits for: the other arm has *reached* its waypoint, or is *done*
#: with it (completed the leg ending there and moved on).
WAIT_KINDS: tuple[str, ...] = ("reached", "done")
#: Default arrival tolerance of a wait (metres): a gripper event's default ``within``.
WAIT_WITHIN = 0.0015


def _legs(n_waypoints: int, cuts: set[int] | list[int]) -> list[tuple[int, int]]:
    """``(first, last)`` of each leg of a route of ``n_waypoints`` cut at ``cuts`` (the start
    and the end are never cuts)."""
    if n_waypoints == 1:
        return [(0, 0)]
    inner = sorted(c for c in set(cuts) if 0 < c < n_waypoints - 1)
    bounds = [0, *inner, n_waypoints - 1]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


@dataclass(frozen=True)
class GripperEvent:
    """Open or close the jaws at a waypoint of the plan.

    Args:
        waypoint: index into :attr:`ReferencePlan.waypoints`.
        kind: ``"open"`` or ``"close"``.
        within: the event fires once the tool tip is this close to the waypoint (metres).
        yaw_within: a ``"close"`` event also waits until the tool's yaw is this close to the
            yaw target of its waypoint (radians): the jaws must be across the object.
    """

    waypoint: int
    kind: str
    within: float = 0.0015
    yaw_within: float = 0.05

    def __post_init__(self) -> None:
        if isinstance(self.waypoint, bool) or not isinstance(self.waypoint, (int, np.integer)):
            raise TypeError(f"waypoint must be an integer index, got {self.waypoint!r}")
        if self.waypoint < 0:
            raise ValueError(f"waypoint must be >= 0, got {self.waypoint}")
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"kind must be one of {sorted(EVENT_KINDS)}, got {self.kind!r}")
        for name in ("within", "yaw_within"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")

    @property
    def jaw(self) -> float:
        """The jaw action entry this event sets (``+1`` open, ``-1`` close)."""
        return EVENT_KINDS[self.kind]


@dataclass(frozen=True)
class ReferencePlan:
    """Waypoints, yaw targets and gripper events of one episode (see the module docstring).

    Args:
        waypoints: tool-tip waypoints ``(K, 3)`` (world, metres), start to end: the same as
            ``reference_path()``.
        yaw: yaw target ``(K,)`` (radians) of the tool while it heads for each waypoint.
        events: gripper events, in the order of their waypoints (strictly increasing).
        grasp_flag: index of the observation entry that reads ``1`` while the jaws hold the
            task object (``None``: the task has no grasp, and a plan with events needs one).
    """

    waypoints: np.ndarray
    yaw: np.ndarray
    events: tuple[GripperEvent, ...] = field(default_factory=tuple)
    grasp_flag: int | None = None

    def __post_init__(self) -> None:
        w = np.asarray(self.waypoints, dtype=np.float64)
        if w.ndim != 2 or w.shape[0] < 1 or w.shape[1] != 3 or not np.all(np.isfinite(w)):
            raise ValueError(f"waypoints must be a finite (K, 3) array, got shape {w.shape}")
        y = np.asarray(self.yaw, dtype=np.float64)
        if y.shape != (w.shape[0],) or not np.all(np.isfinite(y)):
            raise ValueError(f"yaw must be a finite ({w.shape[0]},) array, got shape {y.shape}")
        events = tuple(self.events)
        for e in events:
            if not isinstance(e, GripperEvent):
                raise TypeError(f"events must be GripperEvent objects, got {e!r}")
            if e.waypoint >= w.shape[0]:
                raise ValueError(f"event {e} is at waypoint {e.waypoint}, the plan has "
                                 f"{w.shape[0]}")
        at = [e.waypoint for e in events]
        if any(b <= a for a, b in zip(at[:-1], at[1:], strict=False)):
            raise ValueError(f"events must be at strictly increasing waypoints, got {at}")
        if events and self.grasp_flag is None:
            raise ValueError("a plan with gripper events needs grasp_flag (the observation "
                             "entry of the grasped flag)")
        w.setflags(write=False)
        y.setflags(write=False)
        object.__setattr__(self, "waypoints", w)
        object.__setattr__(self, "yaw", y)
        object.__setattr__(self, "events", events)

    def legs(self) -> list[tuple[int, int]]:
        """``(first, last)`` waypoint indices of each leg: the route cut at every event's
        waypoint after the start (consecutive legs share that waypoint)."""
        return _legs(len(self.waypoints), [e.waypoint for e in self.events])

    def event_at(self, waypoint: int) -> GripperEvent | None:
        """The event at ``waypoint``, or ``None``."""
        for e in self.events:
            if e.waypoint == waypoint:
                return e
        return None

    def same_route(self, other: ReferencePlan | None) -> bool:
        """Whether ``other`` has the same waypoints and events (a follower's cue that a new
        episode started when they differ)."""
        return (isinstance(other, ReferencePlan) and other.waypoints.shape == self.waypoints.shape
                and bool(np.allclose(other.waypoints, self.waypoints))
                and other.events == self.events and bool(np.allclose(other.yaw, self.yaw)))


@dataclass(frozen=True)
class ArmWait:
    """Arm ``arm`` holds ``waypoint`` of its plan until arm ``other`` has got to
    ``other_waypoint`` of its own (see the module docstring).

    Args:
        arm: the waiting arm (an index into :attr:`MultiArmPlan.arms`).
        waypoint: the waypoint of its plan it holds (its route is cut there).
        other: the arm waited for (not ``arm``).
        other_waypoint: a leg end of ``other``'s plan (an event's or a wait's waypoint, or its
            last waypoint).
        until: ``"reached"``: ``other`` is on the leg ending at ``other_waypoint`` with its tip
            within ``within`` of it, or has gone past it; ``"done"``: ``other`` has completed
            that leg (its event fired and took effect, its own waits were met) and moved on,
            so ``other_waypoint`` must not be its last waypoint (the last leg never ends).
        within: metres; how close ``other``'s tip must be for ``"reached"``, and the waiting
            arm's own tip to ``waypoint`` when no event is there.
    """

    arm: int
    waypoint: int
    other: int
    other_waypoint: int
    until: str = "done"
    within: float = WAIT_WITHIN

    def __post_init__(self) -> None:
        for name in ("arm", "waypoint", "other", "other_waypoint"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be an integer index >= 0, got {value!r}")
        if self.other == self.arm:
            raise ValueError(f"an arm cannot wait for itself (arm {self.arm})")
        if self.until not in WAIT_KINDS:
            raise ValueError(f"until must be one of {WAIT_KINDS}, got {self.until!r}")
        if not (isinstance(self.within, (int, float)) and np.isfinite(self.within)
                and self.within > 0):
            raise ValueError(f"within must be a positive finite number, got {self.within!r}")


@dataclass(frozen=True)
class MultiArmPlan:
    """The plans of several arms executed side by side, and the waits that order them (see the
    module docstring).

    Args:
        arms: one :class:`ReferencePlan` per arm, in the env's arm order; each has its own
            ``grasp_flag`` (the observation entry of *that* arm's held flag).
        waits: the :class:`ArmWait` s; a wait's ``other_waypoint`` must be a leg end of the
            other arm's plan.
    """

    arms: tuple[ReferencePlan, ...]
    waits: tuple[ArmWait, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        arms = tuple(self.arms)
        if len(arms) < 2 or not all(isinstance(a, ReferencePlan) for a in arms):
            raise ValueError(f"a multi-arm plan needs a ReferencePlan per arm (two or more), "
                             f"got {self.arms!r:.80}")
        waits = tuple(self.waits)
        object.__setattr__(self, "arms", arms)
        object.__setattr__(self, "waits", waits)
        for w in waits:
            if not isinstance(w, ArmWait):
                raise TypeError(f"waits must be ArmWait objects, got {w!r}")
            if max(w.arm, w.other) >= len(arms):
                raise ValueError(f"{w} names an arm beyond the plan's {len(arms)}")
            if w.waypoint >= len(arms[w.arm].waypoints):
                raise ValueError(f"{w} waits at waypoint {w.waypoint}, arm {w.arm}'s plan has "
                                 f"{len(arms[w.arm].waypoints)}")
        for w in waits:  # (every wait's own cut is known now)
            other = arms[w.other]
            ends = {last for _, last in self.legs(w.other)}
            if w.other_waypoint not in ends:
                raise ValueError(f"{w} waits for waypoint {w.other_waypoint} of arm {w.other}, "
                                 f"which is not a leg end of its plan ({sorted(ends)})")
            if w.until == "done" and w.other_waypoint == len(other.waypoints) - 1:
                raise ValueError(f"{w} waits until arm {w.other} is done with its last "
                                 "waypoint, which never happens: use until='reached'")

    @property
    def n_arms(self) -> int:
        """The number of arms."""
        return len(self.arms)

    def legs(self, arm: int) -> list[tuple[int, int]]:
        """``(first, last)`` waypoint indices of each leg of arm ``arm``'s route: cut at its
        events and its waits."""
        plan = self.arms[arm]
        cuts = [e.waypoint for e in plan.events] + [w.waypoint for w in self.waits
                                                     if w.arm == arm]
        return _legs(len(plan.waypoints), cuts)

    def waits_at(self, arm: int, waypoint: int) -> tuple[ArmWait, ...]:
        """The waits of arm ``arm`` at its waypoint ``waypoint``."""
        return tuple(w for w in self.waits if w.arm == arm and w.waypoint == waypoint)

    def padded_waypoints(self) -> np.ndarray:
        """Every arm's waypoints as one array ``(n_arms, K, 3)``, ``K`` the longest plan's
        length; a shorter plan is padded with its last waypoint (which a follower holds)."""
        k = max(len(a.waypoints) for a in self.arms)
        return np.stack([np.vstack([a.waypoints, np.repeat(a.waypoints[-1:],
                                                           k - len(a.waypoints), axis=0)])
                         for a in self.arms])

    def same_route(self, other: MultiArmPlan | None) -> bool:
        """Whether ``other`` has the same per-arm plans and waits."""
        return (isinstance(other, MultiArmPlan) and other.n_arms == self.n_arms
                and other.waits == self.waits
                and all(a.same_route(b) for a, b in zip(self.arms, other.arms, strict=True)))
