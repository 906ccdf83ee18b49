"""Keeping a safety filter's zone rows on zones that move, declared or estimated.

A zone moves under a safety layer in one of two ways:

* **Declared**: its spec has a ``"velocity"`` or a ``"motion"`` (:mod:`ssp_gym.envs.motion`);
  the env moves it at every physics substep and ``zones_version`` does not change. Every
  control step :meth:`ZoneFollower.update` reads the env's zones as arrays
  (:func:`ssp_gym.safety.zone_motion_of`: one cheap call), translates the zone's rows to its
  current centre (no rebuild: :meth:`ssp_gym.safety.SafetyFilter.set_zone_motion` moves the
  planned copies of the barriers' parameters) and gives them the zone's current velocity with
  the error ``e_v = a_max dt / 2`` (``a_max`` the env's acceleration bound, zero for a constant
  velocity; :mod:`ssp_gym.safety.motion`, "Sampled data").
* **Estimated**: a zone changed only through ``set_nogo`` (a new spec each time, no declared
  velocity; each call changes ``zones_version`` and the filter is rebuilt).
  :class:`ZoneVelocityEstimator` matches each new zone to the zone it was before and estimates
  its velocity from the two positions and the time between them.

**Matching zones across ``set_nogo`` calls.** Zones have no identity of their own, so a zone is
matched by shape: to the previous zone *at the same index* when that one has the same type and
size (radius; axis, radius and length for a cylinder; equal to ``SIZE_RTOL``), else to the
nearest previous zone of the same type and size not matched yet; a displacement faster than
:data:`MAX_ESTIMATED_SPEED` is a relocation, not a motion (no estimate). A zone without a match
is new: no estimate until it moves again. A reset forgets everything (a new episode places new
zones).

**The estimate and its error bound.** After a move at time ``t`` the estimate is ``v = (c_t -
c_prev) / (t - t_prev)``, the average velocity since the zone's previous move, and ``e_v`` the
largest change between consecutive estimates over the last :data:`ESTIMATE_WINDOW` moves,
per axis, the first estimate counting as a change from still (``|v|``: "anything between still
and twice as fast"). The
guarantee of :mod:`ssp_gym.safety.motion` holds for the next move when its average velocity
is within ``e_v`` of ``v``: a zone moved at a steady rate (the same displacement per step) is
covered exactly from its second move on. Not covered: the first move of a zone (and a move
after a pause), which the filter sees only once it happened: the guard band (``margin``, 1 mm
by default) covers such a jump up to its width. A zone not moved again within
:data:`EXPIRY_FACTOR` times its last interval has stopped: its estimate is dropped.

A zone moved by 2 mm every 0.1 s: 20 mm/s, with the first estimate's change (from still) in
the error bound for ``ESTIMATE_WINDOW`` moves:

>>> est = ZoneVelocityEstimator()
>>> sphere = {"type": "sphere", "radius": 0.01}
>>> est.observe([dict(sphere, center=[0.0, 0.0, 0.0])], time=0.0)
[None]
>>> for k in range(1, 6):
...     v, e = est.observe([dict(sphere, center=[0.002 * k, 0.0, 0.0])], time=0.1 * k)[0]
...     print(round(v[0], 6), round(e[0], 6))
0.02 0.02
0.02 0.02
0.02 0.02
0.02 0.0
0.02 0.0
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ssp_gym.safety import MovingZonesEnv, SafetyFilter, zone_motion_of
from ssp_gym.safety.motion import sampled_velocity_error

__all__ = [
    "BatchZoneFollower",
    "ESTIMATE_WINDOW",
    "EXPIRY_FACTOR",
    "MAX_ESTIMATED_SPEED",
    "SIZE_RTOL",
    "ZoneFollower",
    "ZoneVelocityEstimator",
]

#: How many consecutive moves of a zone the estimate's error bound looks back over.
ESTIMATE_WINDOW = 3
#: A zone not moved again within this many times its last interval between moves has stopped.
EXPIRY_FACTOR = 2.0
#: A displacement faster than this (m/s) between two ``set_nogo`` calls is a relocation of the
#: zone, not a motion (tissue moves at centimetres per second).
MAX_ESTIMATED_SPEED = 0.2
#: Relative tolerance on the sizes (radius, length) and the axis by which zones are matched.
SIZE_RTOL = 1e-9


def _shape_key(spec: Mapping[str, Any]) -> tuple:
    """What must agree for two specs to be the same zone: type and size (not position)."""
    if spec["type"] == "sphere":
        return ("sphere", float(spec["radius"]))
    axis = np.asarray(spec["axis"], dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    if axis[np.argmax(np.abs(axis))] < 0:  # an axis and its opposite are the same cylinder
        axis = -axis
    return ("cylinder", float(spec["radius"]), float(spec["length"]), *axis.tolist())


def _same_shape(a: tuple, b: tuple) -> bool:
    return a[0] == b[0] and len(a) == len(b) and all(
        math.isclose(x, y, rel_tol=SIZE_RTOL, abs_tol=1e-12) for x, y in zip(a[1:], b[1:]))


@dataclass
class _Track:
    """One zone followed across ``set_nogo`` calls."""

    shape: tuple
    center: np.ndarray
    time: float  # when the zone reached ``center``
    velocity: np.ndarray | None = None  # the estimate (None: none yet)
    error: np.ndarray | None = None
    interval: float = math.inf  # time between its last two moves
    changes: deque = field(default_factory=lambda: deque(maxlen=ESTIMATE_WINDOW))


class ZoneVelocityEstimator:
    """Velocities of zones that only move through ``set_nogo`` (module docstring)."""

    def __init__(self) -> None:
        self._tracks: list[_Track | None] = []

    def reset(self) -> None:
        """Forget every zone (a new episode)."""
        self._tracks = []

    def observe(self, specs: Sequence[Mapping[str, Any]], time: float,
                skip: Sequence[bool] | None = None) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """The zones after a change at ``time`` (seconds): per zone ``(velocity, error)``
        ``(3,)`` arrays, or ``None`` without an estimate. ``skip[i]``: zone ``i`` declares its
        own velocity (not estimated, not followed)."""
        old = list(self._tracks)
        used = [False] * len(old)
        new: list[_Track | None] = []
        out: list[tuple[np.ndarray, np.ndarray] | None] = []
        for i, spec in enumerate(specs):
            if skip is not None and skip[i]:
                new.append(None)
                out.append(None)
                continue
            shape = _shape_key(spec)
            center = np.asarray(spec["center"], dtype=np.float64)
            j = self._match(old, used, i, shape, center)
            if j is None:
                track = _Track(shape, center, float(time))
            else:
                used[j] = True
                track = old[j]
                self._moved(track, center, float(time))
            new.append(track)
            out.append(None if track.velocity is None else (track.velocity, track.error))
        self._tracks = new
        return out

    @staticmethod
    def _match(old: list[_Track | None], used: list[bool], i: int, shape: tuple,
               center: np.ndarray) -> int | None:
        if i < len(old) and not used[i] and old[i] is not None and _same_shape(old[i].shape,
                                                                                 shape):
            return i
        best, best_d = None, math.inf
        for j, track in enumerate(old):
            if used[j] or track is None or not _same_shape(track.shape, shape):
                continue
            d = float(np.linalg.norm(center - track.center))
            if d < best_d:
                best, best_d = j, d
        return best

    @staticmethod
    def _moved(track: _Track, center: np.ndarray, time: float) -> None:
        step = center - track.center
        if not np.any(step):
            return  # not moved by this call (another zone was)
        elapsed = time - track.time
        track.center = center
        track.time = time
        if elapsed <= 0.0:
            return  # a jump without elapsed time: no rate to learn, the estimate is kept
        v = step / elapsed
        if float(np.linalg.norm(v)) > MAX_ESTIMATED_SPEED:  # a relocation
            track.velocity, track.error, track.interval = None, None, math.inf
            track.changes.clear()
            return
        before = np.zeros(3) if track.velocity is None else track.velocity
        track.changes.append(np.abs(v - before))
        track.velocity = v
        track.error = np.max(np.stack(tuple(track.changes)), axis=0)
        track.interval = elapsed

    def expire(self, time: float) -> bool:
        """Drop the estimates of zones not moved within ``EXPIRY_FACTOR`` times their last
        interval (they stopped); whether any was dropped."""
        dropped = False
        for track in self._tracks:
            if track is not None and track.velocity is not None and (
                    time - track.time > EXPIRY_FACTOR * track.interval + 1e-12):
                track.velocity, track.error = None, None
                track.changes.clear()
                dropped = True
        return dropped

    def estimates(self) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """The current ``(velocity, error)`` of every zone of the last :meth:`observe` (``None``
        where there is none)."""
        return [None if t is None or t.velocity is None else (t.velocity, t.error)
                for t in self._tracks]

    @property
    def active(self) -> bool:
        """Whether some zone has an estimate (then :meth:`expire` must be asked every step)."""
        return any(t is not None and t.velocity is not None for t in self._tracks)


class ZoneFollower:
    """Keeps one system's zone rows on the env's zones as they move (module docstring).

    A safety layer calls :meth:`reset` at every episode start, :meth:`bind` after every filter
    (re)build for the env's current zones, :meth:`tick` once per control step and, when
    :attr:`live`, :meth:`update` before evaluating the barriers at a new measured state. The
    clock is the number of control steps since the reset times ``dt``. (The batched filter
    uses :meth:`bind_rows` and :meth:`advance`, the same without a
    :class:`~ssp_gym.safety.SafetyFilter`.)

    A filter's rows belong to zone ``i`` when their barrier's ``zone_index`` is ``i`` (set by
    :func:`~ssp_gym.wrappers.spatial_rows.spatial_barriers`); a row keeps its offset from the zone's
    centre (a tool point's shifted copy of the zone) as the zone moves.
    """

    def __init__(self, estimate: bool = True) -> None:
        self.estimate = bool(estimate)
        self.estimator = ZoneVelocityEstimator()
        self.steps = 0
        self.dt = 0.0
        #: Whether :meth:`update` has work every step (declared moving zones or estimates).
        self.live = False
        #: The moving rows (indices into the barriers bound) and their velocities and errors.
        self.rows = np.zeros(0, dtype=np.int64)
        self.velocity = np.zeros((0, 3))
        self.error = np.zeros((0, 3))
        self._barriers: Sequence[Any] = ()
        self._zone = np.zeros(0, dtype=np.int64)  # zone of each moving row
        self._offset = np.zeros((0, 3))
        self._declared = np.zeros(0, dtype=bool)  # per moving row: the zone declares its motion
        self._n_zones = 0
        self._any_declared = False
        self._centers = np.zeros((0, 3))  # the moving rows' zone centres now
        self._motion_of: Any = None  # the bound contract's zone_motion (or its default)

    @property
    def time(self) -> float:
        """Seconds since the reset on the follower's clock."""
        return self.steps * self.dt

    @property
    def declares(self) -> bool:
        """Whether some zone declares its own motion (then :meth:`advance` needs the env's
        ``zone_motion_of`` every step)."""
        return self._any_declared

    def reset(self) -> None:
        """A new episode: the clock restarts and the estimator forgets every zone."""
        self.steps = 0
        self.estimator.reset()
        self.live = False

    def tick(self) -> None:
        """One control step has passed."""
        self.steps += 1

    def bind_rows(self, barriers: Sequence[Any], specs: Sequence[Mapping[str, Any]],
                  motion: Any, dt: float) -> None:
        """Rows of ``barriers`` (one system's, in row order) built for the zones ``specs``
        (``zone_specs()``): which move, at which velocity and error. ``motion``: a callable
        giving the env's ``zone_motion_of`` arrays, asked only when a zone declares a motion."""
        self.dt = float(dt)
        declared = [bool(np.any(np.asarray(sp.get("velocity", (0.0, 0.0, 0.0)), dtype=float)))
                    or "motion" in sp for sp in specs]
        estimates: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(specs)
        if self.estimate:
            estimates = self.estimator.observe(specs, self.time, skip=declared)
        arrays = motion() if any(declared) else None
        rows, zones, offsets, flags, vel, err = [], [], [], [], [], []
        for r, bar in enumerate(barriers):
            z = getattr(bar, "zone_index", None)
            if z is None or z >= len(specs) or not (declared[z] or estimates[z] is not None):
                continue
            center = bar.zone_center()
            if center is None:
                continue
            rows.append(r)
            zones.append(z)
            offsets.append(np.asarray(center) - np.asarray(specs[z]["center"], dtype=float))
            flags.append(declared[z])
            if declared[z]:
                vel.append(arrays["velocity"][z])
                err.append(sampled_velocity_error(arrays["acceleration"][z], self.dt))
            else:
                vel.append(estimates[z][0])
                err.append(estimates[z][1])
        self._barriers = barriers
        self._n_zones = len(specs)
        self.rows = np.asarray(rows, dtype=np.int64)
        self._zone = np.asarray(zones, dtype=np.int64)
        self._offset = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
        self._declared = np.asarray(flags, dtype=bool)
        self._any_declared = bool(self._declared.any())
        # the declared rows as a slice when they are all of them (cheaper indexing every step)
        self._declared_sel = slice(None) if self._declared.all() else self._declared
        self._declared_zone = self._zone[self._declared]
        self.velocity = np.asarray(vel, dtype=np.float64).reshape(-1, 3)
        self.error = np.asarray(err, dtype=np.float64).reshape(-1, 3)
        self._centers = np.array([barriers[r].zone_center() for r in rows],
                                 dtype=np.float64).reshape(-1, 3)
        self.live = self._any_declared or self.estimator.active

    def advance(self, motion: Mapping[str, np.ndarray] | None) -> np.ndarray | None:
        """The per-step update of :attr:`velocity` and :attr:`error`: declared zones' from
        ``motion`` (the env's ``zone_motion_of`` now; ``None`` when none declares), estimates
        of zones that stopped dropped. Returns the moving rows' zone centres ``(P, 3)`` now
        (``None`` when no row moved), for the caller to translate the barriers to."""
        if self.estimator.active and self.estimator.expire(self.time):
            estimates = self.estimator.estimates()
            for p, z in enumerate(self._zone.tolist()):
                if not self._declared[p] and estimates[z] is None:
                    self.velocity[p] = 0.0
                    self.error[p] = 0.0
            self.live = self._any_declared or self.estimator.active
        if not self._any_declared or motion is None:
            return None
        center = motion["center"]
        if center.shape[0] != self._n_zones:
            raise ValueError(
                f"the env reports {center.shape[0]} zones but the filter was built for "
                f"{self._n_zones} without zones_version changing: an env must increase "
                "zones_version whenever it replaces its zones (ssp_gym.safety.SafetyEnv)")
        sel = self._declared_sel
        zone = self._declared_zone
        self.velocity[sel] = motion["velocity"][zone]
        # the env's acceleration bounds are >= 0 by construction: a_max dt / 2 directly
        self.error[sel] = (0.5 * self.dt) * motion["acceleration"][zone]
        self._centers[sel] = center[zone] + self._offset[sel]
        return self._centers

    def bind(self, filt: SafetyFilter, contract: Any, dt: float) -> None:
        """After ``filt`` was built for ``contract``'s current zones (``dt``: the control
        period): find each zone's rows, estimate the velocities of zones that changed without
        a declared one, and give the filter the moving rows' velocities."""
        self._motion_of = (contract.zone_motion if isinstance(contract, MovingZonesEnv)
                           else lambda: zone_motion_of(contract))  # (one protocol check)
        self.bind_rows(filt.barriers, contract.zone_specs(), self._motion_of, dt)
        self._apply(filt, None)

    def update(self, filt: SafetyFilter, contract: Any) -> None:
        """Every control step while :attr:`live`: declared zones' rows to the zones' current
        centres and velocities; estimates of zones that stopped dropped (``contract``: the env
        :meth:`bind` read)."""
        centers = self.advance(self._motion_of() if self._any_declared else None)
        self._apply(filt, centers)

    def _apply(self, filt: SafetyFilter, centers: np.ndarray | None) -> None:
        """The moving rows into ``filt`` (none left: its rows are those of still zones)."""
        if self.rows.size and (self.live or centers is not None):
            filt.set_zone_motion(self.rows, self.velocity, self.error, centers)
        else:
            filt.set_zone_motion(None)


class BatchZoneFollower:
    """A :class:`ZoneFollower` per system of a batched filter (the vector shell): rows are
    :class:`~ssp_gym.safety.PerSystemBarrier` s whose member ``i`` is system ``i``'s barrier,
    so each system's moving zones translate their own members and give the rows per-system
    velocities (:class:`~ssp_gym.safety.motion.RowMotion` with ``(N, P, 3)`` arrays)."""

    def __init__(self, n_systems: int, estimate: bool = True) -> None:
        self.followers = [ZoneFollower(estimate) for _ in range(n_systems)]

    @property
    def live(self) -> bool:
        """Whether some system's follower has work every step."""
        return any(f.live for f in self.followers)

    @property
    def declares(self) -> bool:
        """Whether some system has a zone that declares its motion."""
        return any(f.declares for f in self.followers)

    def reset(self, which: np.ndarray) -> None:
        """New episodes in the systems of the mask ``which``."""
        for i in np.flatnonzero(which):
            self.followers[i].reset()

    def tick(self, which: np.ndarray) -> None:
        """A control step passed in the systems of the mask ``which``."""
        for i in np.flatnonzero(which):
            self.followers[i].tick()

    def bind(self, which: np.ndarray, barriers: Sequence[Sequence[Any]],
             specs: Sequence[Sequence[Mapping[str, Any]]], motion: Any, dt: float) -> None:
        """Systems in ``which`` were rebuilt: ``barriers[i]`` (system ``i``'s rows in order) for
        the zones ``specs[i]``; ``motion(i)`` gives system ``i``'s ``zone_motion_of``
        arrays."""
        for i in np.flatnonzero(which):
            self.followers[i].bind_rows(barriers[i], specs[i], lambda i=i: motion(i), dt)

    def update(self, single: SafetyFilter, motions: Sequence[Mapping[str, Any]] | None,
               which: np.ndarray) -> None:
        """Every step while :attr:`live`: the declared zones of the systems in the mask
        ``which`` to their current centres and velocities (``motions[i]``: system ``i``'s
        arrays, ``None`` when no zone declares a motion), then :meth:`apply`."""
        for i, f in enumerate(self.followers):
            if not (f.live and which[i]):
                continue
            centers = f.advance(None if motions is None else motions[i])
            if centers is None:
                continue
            for p, row in enumerate(f.rows.tolist()):
                single.barriers[row].move_members([i], centers[p:p + 1])
        self.apply(single)

    def apply(self, single: SafetyFilter) -> None:
        """Every system's moving rows into the batched problem's ``single`` filter."""
        rows = sorted({int(r) for f in self.followers for r in f.rows.tolist()})
        if not rows:
            single.set_zone_motion(None)
            return
        where = {r: p for p, r in enumerate(rows)}
        shape = (len(self.followers), len(rows), 3)
        velocity, error = np.zeros(shape), np.zeros(shape)
        for i, f in enumerate(self.followers):
            for p, row in enumerate(f.rows.tolist()):
                velocity[i, where[row]] = f.velocity[p]
                error[i, where[row]] = f.error[p]
        single.set_zone_motion(rows, velocity, error)
