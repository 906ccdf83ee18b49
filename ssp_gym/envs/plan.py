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

__all__ = ["EVENT_KINDS", "GripperEvent", "ReferencePlan"]

#: What a gripper event does, and the jaw action entry it sets.
EVENT_KINDS: dict[str, float] = {"open": 1.0, "close": -1.0}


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
        cuts = [e.waypoint for e in self.events if 0 < e.waypoint < len(self.waypoints) - 1]
        bounds = [0, *cuts, len(self.waypoints) - 1]
        if len(self.waypoints) == 1:
            return [(0, 0)]
        return list(zip(bounds[:-1], bounds[1:], strict=True))

    def event_at(self, waypoint: int) -> GripperEvent | None:
        """The event at ``waypoint``, or ``None``."""
        for e in self.events:
            if e.waypoint == waypoint:
                return e
        return None

    def same_route(self, other: ReferencePlan | None) -> bool:
        """Whether ``other`` has the same waypoints and events (a follower's cue that a new
        episode started when they differ)."""
        return (other is not None and other.waypoints.shape == self.waypoints.shape
                and bool(np.allclose(other.waypoints, self.waypoints))
                and other.events == self.events and bool(np.allclose(other.yaw, self.yaw)))
