"""The zone faults of ``ssp-gym stress``: no-go zones that jump or move during an episode.

Every wrapper here goes *inside* the safety filter (the filter does not know about it) and moves
the first zone through the env's public ``env.unwrapped.set_nogo``; the filter follows the env's
current zones on its next step, as it must for any zone change:

* :class:`ZoneShiftWrapper`: the zone jumps 5 mm once (towards the tool where that leaves it
  clear, else sideways), or onto the tool (a collision no filter can prevent);
* :class:`ZoneApproachWrapper`: the zone closes in on the tool with a declared ``"velocity"``,
  for a travel limited so that the tool has room to back away (:func:`backing_room`);
* :class:`ZoneBreathingWrapper`: the zone moves periodically (a declared ``"motion"``), as
  tissue with breathing.

Example:
    >>> import gymnasium as gym, ssp_gym
    >>> env = ZoneApproachWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"), 0.002)
    >>> round(env.speed, 6)  # 2 mm per 0.1 s control step
    0.02
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.envs.zones import approach_spec, zone_from_dict
from ssp_gym.validation import check_real, check_vector

__all__ = [
    "APPROACH_DEPTH",
    "APPROACH_TRIGGER_GAP",
    "BREATHING_AMPLITUDE",
    "BREATHING_PERIOD",
    "ZoneApproachWrapper",
    "ZoneBreathingWrapper",
    "ZoneShiftWrapper",
    "backing_room",
]

#: Earliest step at which :class:`ZoneShiftWrapper` may move the zone, and the last one.
SHIFT_FIRST_STEP = 5
SHIFT_LAST_STEP = 50
#: The zone moves towards the tool only when the tool keeps at least this clearance (metres)
#: to the moved zone: a zone moved *onto* the tool is a collision no filter can prevent.
SHIFT_MIN_CLEARANCE = 0.002
#: Index of the tool tip in ``env.unwrapped.tool_points()`` (wrist-pitch, wrist-yaw, tip, ...):
#: the point the workspace box bounds.
TIP_POINT = 2
#: The approach starts on the first step (from this one on) that ends with the tool within
#: ``APPROACH_TRIGGER_GAP`` of the first zone: the zone closes in while the tool is near it,
#: an adversary pressing on it or the expert passing it.
APPROACH_FIRST_STEP = 1
#: Tool clearance (metres, nearest checked point) to the first zone that starts the approach:
#: two full tool steps.
APPROACH_TRIGGER_GAP = 0.01
#: How far (metres) the approaching zone's surface travels past the nearest tool point's
#: position at the start: a tool that stayed put would be overrun (as deep as the zone's size
#: allows, up to this).
APPROACH_DEPTH = 0.01
#: Clearance (metres) the tool must be able to keep, backing away straight along the approach,
#: to the workspace walls (its tip) and to every other zone (every checked point).
APPROACH_ROOM_CLEARANCE = 0.003
#: Room (metres) the approach leaves on top of its depth: the safety filter's default guard
#: band (1 mm) and 1 mm to spare.
APPROACH_ROOM_SLACK = 0.002
#: An approach whose depth the room cuts below this (metres) is not made ("no room").
APPROACH_MIN_DEPTH = 0.002
#: Resolution and reach (metres) of the search for the room to back away.
ROOM_STEP = 0.0005
ROOM_LIMIT = 0.1
#: Breathing: the zone's centre oscillates by this (metres) about where it was placed, with
#: this period (seconds): tissue moving with breathing, +-5 mm in 3 s (issue 36).
BREATHING_AMPLITUDE = (0.0, 0.0, 0.005)
BREATHING_PERIOD = 3.0
#: The breathing starts after this many steps (the agents place their zones after the reset,
#: so the wrapper moves the zone the agent placed; the filter reads the motion on the next step).
BREATHING_FIRST_STEP = 1


class ZoneShiftWrapper(gym.Wrapper):
    """Moves the first no-go zone by ``distance`` metres once per episode, between two steps,
    through ``env.unwrapped.set_nogo`` (the other zones stay).

    The step is drawn per episode from ``[SHIFT_FIRST_STEP, SHIFT_LAST_STEP]``. The zone moves
    *towards the tool* (along its outward normal at the nearest checked tool point: the worst
    case) when the tool keeps ``SHIFT_MIN_CLEARANCE`` to the moved zone, else sideways
    (perpendicular to that normal) or, failing both, away: a move that leaves the tool closer to
    the zone than ``SHIFT_MIN_CLEARANCE`` or than it already was is never made.

    With ``onto=True`` it moves towards the tool by the tool's clearance plus ``distance``, so
    that the nearest checked tool point ends ``distance`` inside the zone: a collision no filter
    can prevent, which the filter must then *report*.

    ``info["zone_shift"]`` is ``"towards"``, ``"sideways"``, ``"away"`` or ``"onto"`` on the
    step after which the zone moved, else ``None``. Like every ``set_nogo``, the moved zone is
    also what later resets place: give the env its ``nogo`` spec back before the next reset.
    """

    def __init__(self, env: gym.Env, distance: float = 0.005, onto: bool = False) -> None:
        super().__init__(env)
        if not (np.isfinite(distance) and distance > 0):
            raise ValueError(f"distance must be a positive number of metres, got {distance!r}")
        self.distance = float(distance)
        self.onto = bool(onto)
        self._at = -1
        self._steps = 0
        self.rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.rng = np.random.default_rng([seed, 29])
        self._at = int(self.rng.integers(SHIFT_FIRST_STEP, SHIFT_LAST_STEP + 1))
        self._steps = 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        info["zone_shift"] = None
        if self._steps == self._at and not (terminated or truncated):
            info["zone_shift"] = self.shift()
        return obs, reward, terminated, truncated, info

    def shift(self) -> str | None:
        """Move the first zone now (see the class docstring); which way it moved."""
        base = self.env.unwrapped
        specs = base.zone_specs()
        if not specs:
            return None
        points = np.asarray(base.tool_points(), dtype=np.float64)
        zone = base.zones[0]
        centre = np.asarray(zone.center, dtype=np.float64)
        nearest = points[int(np.argmin(zone.signed_distance(points)))]
        towards = _outward_normal(zone, nearest)  # moving the zone along it closes the gap 1:1
        moved = dict(specs[0])
        if self.onto:
            gap = float(zone.signed_distance(nearest[None])[0])
            moved["center"] = (centre + (gap + self.distance) * towards).tolist()
            base.set_nogo([moved, *specs[1:]])
            return "onto"
        side = np.cross(towards, [0.0, 0.0, 1.0])
        if np.linalg.norm(side) < 1e-6:
            side = np.cross(towards, [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        gap = float(zone.signed_distance(points).min())
        need = min(gap, SHIFT_MIN_CLEARANCE)  # never closer to the tool than 2 mm or than now
        for way, direction in (("towards", towards), ("sideways", side), ("sideways", -side),
                               ("away", -towards)):
            moved["center"] = (centre + self.distance * direction).tolist()
            if _clearance(moved, points) >= need:
                base.set_nogo([moved, *specs[1:]])
                return way
        return None


def backing_room(base: Any, direction: np.ndarray, skip: int = 0,
                 clearance: float = APPROACH_ROOM_CLEARANCE) -> float:
    """How far (metres) the tool can translate along the unit ``direction`` from where it is
    before its tip comes within ``clearance`` of a workspace wall or a checked tool point within
    ``clearance`` of a zone other than zone ``skip`` (a wall or zone the tool is already closer
    to than that limits it only as it gets closer still). Searched in ``ROOM_STEP`` steps up to
    ``ROOM_LIMIT``; ``base`` is the env (``env.unwrapped``)."""
    u = np.asarray(direction, dtype=np.float64)
    points = np.asarray(base.tool_points(), dtype=np.float64)
    tip = points[TIP_POINT]
    low = np.minimum(np.asarray(base.workspace_low, dtype=np.float64) + clearance, tip)
    high = np.maximum(np.asarray(base.workspace_high, dtype=np.float64) - clearance, tip)
    ts = np.arange(1, int(round(ROOM_LIMIT / ROOM_STEP)) + 1) * ROOM_STEP
    moved = points[None] + ts[:, None, None] * u  # (T, P, 3)
    ok = np.all((moved[:, TIP_POINT] >= low) & (moved[:, TIP_POINT] <= high), axis=1)
    for i, zone in enumerate(base.zones):
        if i == skip:
            continue
        need = min(clearance, float(zone.signed_distance(points).min()))
        sd = zone.signed_distance(moved.reshape(-1, 3)).reshape(len(ts), -1).min(axis=1)
        ok &= sd >= need
    bad = np.flatnonzero(~ok)
    return float(ts[bad[0]] - ROOM_STEP) if bad.size else float(ts[-1])


class ZoneApproachWrapper(gym.Wrapper):
    """The first no-go zone closes in on the tool at ``step_length`` metres per control step,
    once per episode, with a declared ``"velocity"`` (``ssp_gym.envs.zones.approach_spec``,
    through ``env.unwrapped.set_nogo``), for a limited travel.

    A zone moving at a constant velocity for a whole episode corners the tool against a wall
    (100 steps at 2.5 mm per step is 25 cm: more than the 10 cm workspace), where no filter can
    keep it out. The approach is therefore built so that the tool has room to back away:

    * it starts after the first step (from ``APPROACH_FIRST_STEP`` on) that ends with the tool
      within ``APPROACH_TRIGGER_GAP`` of the zone (an adversary pressing on it, the expert
      passing it); an episode in which the tool never comes that close has no approach;
    * the zone moves along its outward normal at the nearest checked tool point (straight at
      the tool: the gap closes at the full speed) for whole control steps, as many as keep its
      surface's travel within ``depth`` past that point's position at the start (at least
      ``depth - step_length`` past it): a tool that stayed put would be overrun;
    * the depth is cut to the room the tool has behind it (:func:`backing_room`: along the
      approach, to the walls and the other zones, keeping ``APPROACH_ROOM_CLEARANCE``) less
      ``APPROACH_ROOM_SLACK``; an approach cut below ``APPROACH_MIN_DEPTH`` (or below one
      step) is not made.

    ``info["zone_shift"]`` is ``"approach"`` on the step after which the zone starts moving,
    ``"no room"`` where the room forbade it, else ``None``; ``info["zone_approach"]`` then holds
    the ``velocity`` (m/s), ``travel`` (metres) and ``steps``. Like every ``set_nogo``, the
    moving zone is what later resets place: give the env its ``nogo`` spec back before a reset.
    """

    def __init__(self, env: gym.Env, step_length: float, depth: float = APPROACH_DEPTH) -> None:
        super().__init__(env)
        self.step_length = check_real("step_length", step_length, low=0.0, low_open=True,
                                      why="the zone's travel per control step, metres")
        self.depth = check_real("depth", depth, low=0.0, low_open=True,
                                why="how far past the tool the zone travels, metres")
        self.speed = self.step_length / float(env.unwrapped.control_dt)
        self._steps = 0
        self._left: int | None = None
        self._finished = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._steps, self._left, self._finished = 0, None, False
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        info["zone_shift"] = None
        if terminated or truncated:
            return obs, reward, terminated, truncated, info
        if self._left is not None:
            self._left -= 1
            if self._left == 0:
                self._stop()
        elif not self._finished and self._steps >= APPROACH_FIRST_STEP:
            info["zone_shift"] = self.approach(info)
        return obs, reward, terminated, truncated, info

    def approach(self, info: dict[str, Any] | None = None) -> str | None:
        """Start the approach now if the tool is within ``APPROACH_TRIGGER_GAP`` of the first
        zone (see the class docstring): ``"approach"``, ``"no room"`` or ``None`` (no zone, or
        the tool farther away: not yet)."""
        base = self.env.unwrapped
        specs = base.zone_specs()
        if not specs:
            return None
        zone = base.zones[0]
        points = np.asarray(base.tool_points(), dtype=np.float64)
        dists = zone.signed_distance(points)
        gap = float(dists.min())
        if gap > APPROACH_TRIGGER_GAP:
            return None
        self._finished = True
        towards = _outward_normal(zone, points[int(np.argmin(dists))])
        depth = min(self.depth, backing_room(base, towards) - APPROACH_ROOM_SLACK)
        steps = int(np.floor((max(gap, 0.0) + depth) / self.step_length + 1e-9))
        if depth < APPROACH_MIN_DEPTH or steps < 1:
            return "no room"
        moved = approach_spec(specs[0], np.asarray(specs[0]["center"]) + towards, self.speed)
        base.set_nogo([moved, *specs[1:]])
        self._left = steps
        if info is not None:
            info["zone_approach"] = {"velocity": moved["velocity"],
                                     "travel": steps * self.step_length, "steps": steps}
        return "approach"

    def _stop(self) -> None:
        base = self.env.unwrapped
        specs = base.zone_specs()
        specs[0] = dict(specs[0], velocity=[0.0, 0.0, 0.0])
        base.set_nogo(specs)
        self._left = None


class ZoneBreathingWrapper(gym.Wrapper):
    """The first no-go zone moves periodically (``"motion"``, :mod:`ssp_gym.envs.motion`):
    its centre oscillates by ``amplitude`` (metres, per axis) about where it was, with
    ``period`` seconds, from the end of step ``BREATHING_FIRST_STEP`` to the end of the episode
    (phase 0: it starts at its placed centre, moving along ``+amplitude``).

    With the default zone (or the ``route`` agent's) the zone breathes on the expert's route.
    ``info["zone_shift"]`` is ``"breathing"`` on the step after which it starts, else ``None``.
    Like every ``set_nogo``, the moving zone is what later resets place.
    """

    def __init__(self, env: gym.Env, amplitude: Any = BREATHING_AMPLITUDE,
                 period: float = BREATHING_PERIOD) -> None:
        super().__init__(env)
        amp = check_vector("amplitude", amplitude, size=3)
        if not np.any(amp != 0):
            raise ValueError("amplitude must not be all zero (metres per axis): a still zone "
                             "does not breathe")
        self.amplitude = amp
        self.period = check_real("period", period, low=0.0, low_open=True,
                                 why="the breathing period, seconds")
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._steps = 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        info["zone_shift"] = None
        if self._steps == BREATHING_FIRST_STEP and not (terminated or truncated):
            info["zone_shift"] = self.start()
        return obs, reward, terminated, truncated, info

    def start(self) -> str | None:
        """Make the first zone breathe from now on; ``"breathing"`` (``None``: no zone)."""
        base = self.env.unwrapped
        specs = base.zone_specs()
        if not specs:
            return None
        first = {k: v for k, v in specs[0].items() if k not in ("velocity", "motion")}
        first["motion"] = {"amplitude": self.amplitude.tolist(), "period": self.period,
                           "phase": 0.0}
        base.set_nogo([first, *specs[1:]])
        return "breathing"


def _outward_normal(zone: Any, point: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Unit gradient of the zone's signed distance at ``point`` (central differences)."""
    grad = np.array([float(zone.signed_distance((point + h * e)[None])[0]
                           - zone.signed_distance((point - h * e)[None])[0]) / (2 * h)
                     for e in np.eye(3)])
    norm = float(np.linalg.norm(grad))
    return grad / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


def _clearance(spec: dict[str, Any], points: np.ndarray) -> float:
    return float(zone_from_dict(spec).signed_distance(points).min())
