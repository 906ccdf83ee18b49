"""The no-go zones of one episode on the episode's clock: where moving zones are at a time.

An env holds its zones as they were when their spec took effect (a reset, ``set_nogo``), with
that time ``t0``; a zone with a motion (:mod:`ssp_gym.envs.motion`) is at
``zone.center_at(t - t0)`` at episode time ``t``. :class:`EpisodeZones` answers the questions
the env asks at every physics substep (the zones' centres at the substep times, the tool's
margins against them) and those of a safety layer (the current zones as specs, their centres,
velocities and acceleration bounds). Still zones cost nothing extra: every method takes the
path it took before zones could move.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ssp_gym.envs.motion import LinearMotion, PeriodicMotion
from ssp_gym.envs.tool import zone_margins
from ssp_gym.envs.zones import Zone

__all__ = ["EpisodeZones", "episode_time", "substep_times"]


class EpisodeZones:
    """``zones`` (at their spec's time ``t0``, seconds of episode time) and where they are later.

    >>> from ssp_gym.envs.zones import zone_from_dict
    >>> ez = EpisodeZones([zone_from_dict({"type": "sphere", "center": [0, 0, 0],
    ...                                     "radius": 0.01, "velocity": [0.02, 0, 0]})], t0=0.0)
    >>> ez.centers(0.5).round(4).tolist()
    [[0.01, 0.0, 0.0]]
    """

    def __init__(self, zones: Sequence[Zone], t0: float = 0.0) -> None:
        self.anchored: list[Zone] = list(zones)
        self.t0 = float(t0)
        #: Indices of the zones that move.
        self.moving = [i for i, z in enumerate(self.anchored) if z.moves]
        self._snapshot: tuple[float, list[Zone]] | None = None
        self._still_motion: dict[str, Any] | None = None
        if self.moving:  # every zone's motion as arrays, for motion() (one numpy pass)
            z = len(self.anchored)
            self._c0 = np.array([zone.center for zone in self.anchored]).reshape(z, 3)
            self._lin = np.zeros((z, 3))
            self._amp = np.zeros((z, 3))
            self._omega = np.zeros((z, 1))
            self._phase = np.zeros((z, 1))
            self._sinphi = np.zeros((z, 1))
            for i, zone in enumerate(self.anchored):
                m = zone.motion
                if isinstance(m, LinearMotion):
                    self._lin[i] = m.velocity
                elif isinstance(m, PeriodicMotion):
                    self._amp[i], self._omega[i], self._phase[i] = m.amplitude, m.omega, m.phase
                    self._sinphi[i] = math.sin(m.phase)  # as PeriodicMotion computes it
            self._acc = np.array([zone.acceleration_bound for zone in self.anchored])
            self._acc.setflags(write=False)

    def __len__(self) -> int:
        return len(self.anchored)

    def at(self, t: float) -> list[Zone]:
        """The zones at episode time ``t`` (moving ones re-anchored there; still ones as they
        are). The list of the last ``t`` asked is kept."""
        if not self.moving:
            return self.anchored
        snap = self._snapshot
        if snap is None or snap[0] != t:
            tau = t - self.t0
            snap = self._snapshot = (t, [z.moved(tau) for z in self.anchored])
        return snap[1]

    def centers(self, t: float | np.ndarray) -> np.ndarray:
        """Every zone's centre at time ``t``: ``(Z, 3)``, or ``(Z, T, 3)`` for times ``(T,)``."""
        tau = np.asarray(t, dtype=np.float64) - self.t0
        return np.stack([z.center_at(tau) for z in self.anchored]) if self.anchored else (
            np.zeros((0, 3)) if tau.ndim == 0 else np.zeros((0, tau.size, 3)))

    def margins(self, points: np.ndarray, times: np.ndarray) -> tuple[float, float]:
        """The tip's and the whole tool's smallest signed distance to any zone over the
        substeps: ``points`` ``(5 S, 3)`` (the 5 tool points of each substep, in order) taken at
        ``times`` ``(S,)``; moving zones are placed at each substep's time
        (:func:`ssp_gym.envs.tool.zone_margins`)."""
        if not self.moving:
            return zone_margins(self.anchored, points)
        per_point = points.shape[0] // max(len(times), 1)
        tau = np.asarray(times, dtype=np.float64) - self.t0
        centers: list[np.ndarray | None] = [
            np.repeat(z.center_at(tau), per_point, axis=0) if z.moves else None
            for z in self.anchored]
        return zone_margins(self.anchored, points, centers)

    def motion(self, t: float) -> dict[str, Any]:
        """The zones at time ``t`` as arrays: ``time`` (float, seconds), ``center``,
        ``velocity`` (m/s) and ``acceleration`` (a bound on ``|d velocity / dt|`` per axis,
        m/s^2), each ``(Z, 3)``. Without moving zones the same arrays are returned until the
        zones change (read-only)."""
        if not self.moving:
            cached = self._still_motion
            if cached is None:
                z = len(self.anchored)
                arrays = {
                    "center": np.array([zone.center for zone in self.anchored]).reshape(z, 3),
                    "velocity": np.zeros((z, 3)), "acceleration": np.zeros((z, 3))}
                for a in arrays.values():
                    a.setflags(write=False)
                cached = self._still_motion = arrays
            return {"time": float(t), **cached}
        tau = t - self.t0
        arg = self._omega * tau + self._phase
        return {
            "time": float(t),
            "center": self._c0 + self._lin * tau + self._amp * (np.sin(arg) - self._sinphi),
            "velocity": self._lin + (self._amp * self._omega) * np.cos(arg),
            "acceleration": self._acc,
        }


def substep_times(first_substep: int, substeps: int, physics_dt: float) -> np.ndarray:
    """Episode times ``(substeps,)`` at the end of each physics substep of a control step whose
    first substep is number ``first_substep`` (counted from the reset, from 0)."""
    return (first_substep + 1 + np.arange(substeps)) * physics_dt


def episode_time(substeps_done: int, physics_dt: float) -> float:
    """Episode time after ``substeps_done`` physics substeps (a product, so every episode
    reaches the same times: no drift from summing)."""
    return substeps_done * physics_dt if substeps_done else 0.0
