"""How a no-go zone moves: a constant velocity or a periodic motion (breathing, heartbeat).

A zone spec (a ``nogo=`` / ``set_nogo`` dict, :mod:`ssp_gym.envs.zones`) may carry one of

* ``"velocity": [vx, vy, vz]`` (m/s): the zone translates at that constant velocity,
  ``center(t) = center + velocity * (t - t0)``;
* ``"motion": {"amplitude": [ax, ay, az], "period": T, "phase": phi}`` (metres, seconds,
  radians; ``phase`` optional, default 0): a periodic translation,
  ``center(t) = center + amplitude * (sin(2 pi (t - t0) / T + phi) - sin(phi))``.

``t`` is the episode's simulated time (``0`` at ``reset``, advanced by the physics substeps, so
a seeded episode moves its zones the same way every time) and ``t0`` the time the spec took
effect: ``0`` for the zones of a reset, the moment of the call for ``set_nogo`` during an
episode. ``center`` is where the zone is at ``t0``; a periodic zone oscillates about
``center - amplitude * sin(phi)``, i.e. about ``center`` itself for the default ``phase = 0``,
which is the breathing form ``center0 + amplitude * sin(2 pi t / T + phi)`` with ``center0`` the
mean position.

A spec with ``"motion"`` may also hold ``"velocity"`` only when it is the motion's own velocity at
``t0`` (``amplitude * 2 pi / T * cos(phi)``): that is how an env's ``zone_specs()`` reports a
periodic zone (its current position, current velocity and the phase it has reached), so that
``set_nogo(env.zone_specs())`` keeps every zone on its course. Any other velocity with a motion
is refused (a drift plus an oscillation is not a supported motion). A zero velocity or a zero
amplitude is a still zone.

Only translations: a cylinder keeps its axis. Speeds are limited to :data:`MAX_ZONE_SPEED` and
amplitudes to :data:`MAX_ZONE_AMPLITUDE` (larger values are unit mistakes, e.g. mm/s given as
m/s, in a workspace of 10 cm).

>>> m = parse_motion({"motion": {"amplitude": [0, 0, 0.005], "period": 3.0}}, "zone")
>>> [round(float(v), 6) for v in m.displacement_at(0.75)]  # a quarter period: the full amplitude
[0.0, 0.0, 0.005]
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ssp_gym.validation import check_real, check_vector, describe

__all__ = [
    "LinearMotion",
    "MAX_ZONE_AMPLITUDE",
    "MAX_ZONE_SPEED",
    "MOTION_KEYS",
    "PeriodicMotion",
    "ZoneMotion",
    "parse_motion",
]

#: Largest zone speed accepted (m/s): tissue moves at centimetres per second (a liver with
#: breathing, about 2 cm/s); 1 m/s crosses the whole workspace in a tenth of a second.
MAX_ZONE_SPEED = 1.0
#: Largest periodic amplitude accepted per axis (metres): the task workspace is 10 cm wide.
MAX_ZONE_AMPLITUDE = 0.1
#: Keys of a ``"motion"`` dict (``phase`` may be left out).
MOTION_KEYS = ("amplitude", "period", "phase")
#: How closely a ``"velocity"`` given beside a ``"motion"`` must equal the motion's own velocity
#: at its start (m/s, absolute plus relative to the peak speed): ``zone_specs()`` writes it from
#: the same formula, so a round trip agrees to rounding.
VELOCITY_MATCH_TOL = 1e-9
VELOCITY_MATCH_RTOL = 1e-7


class ZoneMotion:
    """A zone's translation as a function of the time ``tau`` since its spec took effect.

    ``displacement_at(tau)`` and ``velocity_at(tau)`` take a float (returning ``(3,)``) or an
    array of times ``(T,)`` (returning ``(T, 3)``); ``acceleration_bound`` ``(3,)`` bounds
    ``|d velocity / dt|`` per axis at all times; ``advanced(tau)`` is the same motion re-anchored
    ``tau`` later (so that ``center + displacement_at(tau)`` with ``advanced(tau)`` continues
    the same path); ``spec_items()`` the keys a spec of the zone at the start carries.
    """

    acceleration_bound: np.ndarray

    def displacement_at(self, tau: float | np.ndarray) -> np.ndarray:
        """Offset of the centre ``tau`` seconds after the start (metres)."""
        raise NotImplementedError

    def velocity_at(self, tau: float | np.ndarray) -> np.ndarray:
        """Velocity of the centre ``tau`` seconds after the start (m/s)."""
        raise NotImplementedError

    def advanced(self, tau: float) -> ZoneMotion:
        """The motion as seen from ``tau`` seconds after the start."""
        raise NotImplementedError

    def spec_items(self) -> dict[str, Any]:
        """The spec keys of this motion at its start (JSON-able)."""
        raise NotImplementedError


def _times(tau: float | np.ndarray) -> tuple[np.ndarray, bool]:
    t = np.asarray(tau, dtype=np.float64)
    return t.reshape(-1, 1), t.ndim == 0


@dataclass(frozen=True, eq=False)
class LinearMotion(ZoneMotion):
    """A constant velocity ``(3,)`` m/s."""

    velocity: np.ndarray

    def __post_init__(self) -> None:
        self.velocity.setflags(write=False)
        object.__setattr__(self, "acceleration_bound", np.zeros(3))

    def displacement_at(self, tau: float | np.ndarray) -> np.ndarray:
        t, scalar = _times(tau)
        out = t * self.velocity
        return out[0] if scalar else out

    def velocity_at(self, tau: float | np.ndarray) -> np.ndarray:
        t, scalar = _times(tau)
        out = np.broadcast_to(self.velocity, (t.shape[0], 3)).copy()
        return out[0] if scalar else out

    def advanced(self, tau: float) -> LinearMotion:
        return self

    def spec_items(self) -> dict[str, Any]:
        return {"velocity": self.velocity.tolist()}

    def __repr__(self) -> str:
        return f"LinearMotion(velocity={self.velocity.tolist()})"


@dataclass(frozen=True, eq=False)
class PeriodicMotion(ZoneMotion):
    """``amplitude * (sin(omega tau + phase) - sin(phase))``, ``omega = 2 pi / period``."""

    amplitude: np.ndarray
    period: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        self.amplitude.setflags(write=False)
        omega = 2.0 * math.pi / self.period
        object.__setattr__(self, "omega", omega)
        object.__setattr__(self, "acceleration_bound", np.abs(self.amplitude) * omega * omega)

    def displacement_at(self, tau: float | np.ndarray) -> np.ndarray:
        t, scalar = _times(tau)
        out = self.amplitude * (np.sin(self.omega * t + self.phase) - math.sin(self.phase))
        return out[0] if scalar else out

    def velocity_at(self, tau: float | np.ndarray) -> np.ndarray:
        t, scalar = _times(tau)
        out = (self.amplitude * self.omega) * np.cos(self.omega * t + self.phase)
        return out[0] if scalar else out

    def advanced(self, tau: float) -> PeriodicMotion:
        phase = math.fmod(self.phase + self.omega * float(tau), 2.0 * math.pi)
        return PeriodicMotion(self.amplitude.copy(), self.period, phase)

    def spec_items(self) -> dict[str, Any]:
        return {
            "velocity": self.velocity_at(0.0).tolist(),
            "motion": {"amplitude": self.amplitude.tolist(), "period": self.period,
                       "phase": self.phase},
        }

    def __repr__(self) -> str:
        return (f"PeriodicMotion(amplitude={self.amplitude.tolist()}, period={self.period}, "
                f"phase={self.phase:.4f})")


def _velocity(value: Any, where: str) -> np.ndarray:
    v = check_vector(f"{where} 'velocity'", value, size=3)
    speed = float(np.linalg.norm(v))
    if speed > MAX_ZONE_SPEED:
        raise ValueError(
            f"{where} 'velocity' {v.tolist()} has a speed of {speed:.3g} m/s, above "
            f"{MAX_ZONE_SPEED} m/s: velocities are in metres per second (20 mm/s is 0.02)"
        )
    return v


def _periodic(value: Any, where: str) -> PeriodicMotion:
    if not isinstance(value, Mapping):
        raise TypeError(
            f"{where} 'motion' must be a dict {{'amplitude': [ax, ay, az], 'period': seconds, "
            f"'phase': radians}}, got {describe(value)}"
        )
    keys = set(value)
    missing = {"amplitude", "period"} - keys
    if missing:
        raise ValueError(f"{where} 'motion' is missing {sorted(missing)}: got {dict(value)!r}")
    extra = keys - set(MOTION_KEYS)
    if extra:
        raise ValueError(
            f"{where} 'motion' has unknown keys {sorted(extra)}; allowed: {list(MOTION_KEYS)}"
        )
    amplitude = check_vector(f"{where} motion 'amplitude'", value["amplitude"], size=3)
    if np.max(np.abs(amplitude)) > MAX_ZONE_AMPLITUDE:
        raise ValueError(
            f"{where} motion 'amplitude' {amplitude.tolist()} exceeds {MAX_ZONE_AMPLITUDE} m on "
            "an axis: amplitudes are in metres (5 mm is 0.005)"
        )
    period = check_real(f"{where} motion 'period'", value["period"], low=0.0, low_open=True,
                        why="a periodic motion repeats after a positive time (seconds)")
    phase = check_real(f"{where} motion 'phase'", value.get("phase", 0.0))
    motion = PeriodicMotion(amplitude, period, phase)
    peak = float(np.linalg.norm(amplitude)) * motion.omega
    if peak > MAX_ZONE_SPEED:
        raise ValueError(
            f"{where} 'motion' reaches {peak:.3g} m/s (amplitude * 2 pi / period), above "
            f"{MAX_ZONE_SPEED} m/s: lengthen the period or shrink the amplitude"
        )
    return motion


def parse_motion(spec: Mapping[str, Any], where: str) -> ZoneMotion | None:
    """The motion of a zone spec's ``"velocity"`` / ``"motion"`` keys, or ``None`` for a still
    zone (neither key, a zero velocity, a zero amplitude); ``where`` names the zone in errors.
    Raises ``TypeError`` / ``ValueError`` on malformed or impossible values (module docstring)."""
    has_v, has_m = "velocity" in spec, "motion" in spec
    velocity = _velocity(spec["velocity"], where) if has_v else None
    if not has_m:
        if velocity is None or not np.any(velocity):
            return None
        return LinearMotion(velocity)
    motion = _periodic(spec["motion"], where)
    if velocity is not None:
        own = motion.velocity_at(0.0)
        tol = VELOCITY_MATCH_TOL + VELOCITY_MATCH_RTOL * float(np.abs(own).max())
        if np.max(np.abs(velocity - own)) > tol:
            raise ValueError(
                f"{where} has both 'velocity' {velocity.tolist()} and 'motion': beside a motion, "
                "'velocity' may only be the motion's own velocity at its start (amplitude * 2 pi "
                f"/ period * cos(phase) = {own.tolist()}), as zone_specs() reports it; give one "
                "of the two"
            )
    if not np.any(motion.amplitude):
        return None
    return motion
