"""The no-go zones of a PSM env: its ``nogo=`` spec, the zones of each episode, ``set_nogo``.

:class:`ZoneManagement` is a mixin of :class:`~ssp_gym.envs.psm_env.PSMEnv` (and so of the
bimanual env) that holds what the env knows about its zones apart from the simulation: the
spec given as ``nogo=`` or to :meth:`~ZoneManagement.set_nogo` (explicit zones parsed at once,
the default shapes placed on each episode's route), the episode sampling that keeps the start,
objects, goals and the checked tool clear of the zones (``ZONE_CLEARANCE``, at most
``MAX_SAMPLE_TRIES`` samples), and the zones a safety layer reads
(:class:`~ssp_gym.safety.protocols.SafetyEnv`: ``zones``, ``zones_version``, ``zone_specs``,
``zone_motion``, ``episode_time``). The env's ``step`` checks the tool against the zones at every
physics substep and draws them when rendering; the geometry, parsing and drawing functions are
in :mod:`ssp_gym.envs.zones`, the episode's clock in :mod:`ssp_gym.envs.episode_zones`.

Zones may move (a ``"velocity"`` or a periodic ``"motion"`` in their spec, see
:mod:`ssp_gym.envs.motion`): the env places them at every physics substep where they are at that
substep's episode time (:attr:`ZoneManagement.episode_time`, reset to 0 by ``reset``), checks the
tool against them there and, when rendering, draws them there. The clearance rules of a reset hold
at the episode's start only; a moving zone may later reach the tool.

The module is named apart from :mod:`ssp_gym.envs.zones` (the zones themselves, no env) and
:mod:`ssp_gym.envs.episode_zones` (where zones are on the episode's clock, no spec and no
simulator): this is the env's side, the one that needs the env's episode and PyBullet client.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pybullet as p

from ssp_gym.envs.episode_zones import EpisodeZones, episode_time
from ssp_gym.envs.tool import tool_column
from ssp_gym.envs.zones import NogoSpec, Zone, draw_zones, parse_nogo, validate_zones

__all__ = ["MAX_SAMPLE_TRIES", "ZONE_CLEARANCE", "ZoneManagement"]

#: Minimum clearance (metres) the zones must keep from the start, object and goals.
ZONE_CLEARANCE = 0.002
#: How many episode samples are tried before a zone that blocks every sample is reported.
MAX_SAMPLE_TRIES = 100


class ZoneManagement:
    """The env's no-go zones: spec, per-episode placement and the safety layer's reads.

    A mixin: the env class provides the episode (``start_position``, ``first_target``,
    ``goal``, ``_sample_episode``, ``np_random``), the clock (``physics_dt``, with
    ``_substeps_done`` advanced by ``step``), ``arm`` (its RCM), the PyBullet client and
    ``render_mode``; it calls :meth:`_init_zones` in its constructor and
    :meth:`_sample_with_zones` in ``reset``. Tasks override the zone hooks
    :meth:`_protected_points`, :meth:`_tool_poses` and :meth:`_zone_route`.
    """

    # What the env class provides (declared for type checkers; set by the env).
    physics_dt: float
    render_mode: str | None
    start_position: np.ndarray
    first_target: np.ndarray
    goal: np.ndarray
    arm: Any
    np_random: np.random.Generator
    _client: int
    _needs_reset: bool
    _zone_bodies: list[int]
    _sample_episode: Callable[[np.random.Generator], None]

    _zones_version: int = 0
    _substeps_done: int = 0

    def _init_zones(self, nogo: NogoSpec) -> None:
        """Zone specs: explicit zones are parsed now (malformed specs raise here); the string
        forms are placed on each episode's route in ``reset``."""
        self._nogo_spec, self._nogo_is_default, self._fixed_zones = self._parse_nogo(nogo)
        self.zones = list(self._fixed_zones)

    # ------------------------------------------------------------------ zone hooks of the tasks
    def _protected_points(self) -> dict[str, np.ndarray]:
        """Points the zones must keep clear of (start, first target, goal, objects)."""
        return {
            "start": self.start_position,
            "first target": self.first_target,
            "goal": self.goal,
        }

    def _tool_poses(self) -> dict[str, np.ndarray]:
        """Tip positions the task needs the tool at (start, targets, goal): the zones must leave
        room for the whole checked tool there, not only the tip."""
        return {"start": self.start_position, "first target": self.first_target, "goal": self.goal}

    def _zone_route(self) -> tuple[np.ndarray, np.ndarray]:
        """Segment on which the default zones are placed: the start and the first target."""
        return self.start_position, self.first_target

    # ------------------------------------------------------------------ specs and episodes
    @classmethod
    def _parse_nogo(cls, nogo: NogoSpec) -> tuple[NogoSpec, bool, list[Zone]]:
        """``(spec, has default shapes, explicit zones)``; malformed specs raise ValueError."""
        is_default = cls._spec_has_default(nogo)
        if is_default:
            # validate the shape names and dicts now by placing them on a dummy route
            parse_nogo(nogo, np.zeros(3), np.array([0.05, 0.0, 0.0]))
            return nogo, True, []
        return nogo, False, parse_nogo(nogo, np.zeros(3), np.ones(3))

    @staticmethod
    def _spec_has_default(spec: NogoSpec) -> bool:
        if isinstance(spec, str):
            return True
        if isinstance(spec, (list, tuple)):
            return any(isinstance(item, str) for item in spec)
        return False

    def _sample_with_zones(self) -> list[Zone]:
        """Sample an episode whose start, object and goals the zones keep clear of."""
        error: ValueError | None = None
        for _ in range(MAX_SAMPLE_TRIES):
            self._sample_episode(self.np_random)
            start, first = self._zone_route()
            zones = (
                parse_nogo(self._nogo_spec, start, first)
                if self._nogo_is_default
                else list(self._fixed_zones)
            )
            try:
                self._validate_zones(zones)
            except ValueError as exc:
                error = exc
                continue
            return zones
        raise ValueError(
            f"{error} (no episode out of {MAX_SAMPLE_TRIES} samples keeps the start, objects and "
            "goals clear of the no-go zones: move or shrink the zones)"
        )

    def _validate_zones(self, zones: list[Zone]) -> None:
        """Raise :class:`ValueError` unless the zones keep clear of the protected points and of
        the whole checked tool at every pose the task needs (see ``TOOL_COLUMN``)."""
        validate_zones(zones, self._protected_points(), margin=ZONE_CLEARANCE)
        for name, point in self._tool_poses().items():
            for height, above, slack in tool_column(point, self.arm.rcm):
                validate_zones(zones, {f"tool {height * 1e3:.0f} mm above the {name}": above},
                               margin=ZONE_CLEARANCE + slack)

    # ------------------------------------------------------------------ safety-layer contract
    # (ssp_gym.safety.protocols.SafetyEnv: what a safety layer may read from this env)
    @property
    def zones(self) -> list[Zone]:
        """The no-go zones now: moving ones where they are at :attr:`episode_time`, as if their
        spec took effect now (change them with :meth:`set_nogo`)."""
        return self._zone_set.at(self.episode_time)

    @zones.setter
    def zones(self, zones: list[Zone]) -> None:
        self._zone_set = EpisodeZones(zones, self.episode_time)
        self._zones_version += 1

    @property
    def episode_time(self) -> float:
        """Simulated seconds since the reset (physics substeps times their period): the clock
        moving zones follow, so a seeded episode moves them the same way every time."""
        return episode_time(self._substeps_done, self.physics_dt)

    @property
    def zones_version(self) -> int:
        """Increases whenever the zones are replaced (every reset, every :meth:`set_nogo`).
        A zone moving by its own ``velocity`` / ``motion`` does not change it: its current
        centre and velocity are read with :meth:`zone_motion` (or :meth:`zone_specs`)."""
        return self._zones_version

    def zone_specs(self) -> list[dict[str, Any]]:
        """The current zones as ``nogo=`` dicts (JSON-able, SI units): each zone's current
        position and ``"velocity"`` (zero for a still zone), and a periodic zone's ``"motion"``
        with the phase it has reached, so ``set_nogo(zone_specs())`` keeps every zone on its
        course (:mod:`ssp_gym.envs.motion`)."""
        return [zone.to_dict() for zone in self.zones]

    def zone_motion(self) -> dict[str, Any]:
        """The current zones as arrays, cheap enough for every control step: ``time`` (episode
        seconds), ``center`` ``(Z, 3)``, ``velocity`` ``(Z, 3)`` (m/s) and ``acceleration``
        ``(Z, 3)``, a bound on each zone's ``|d velocity / dt|`` per axis (m/s^2; zero for still
        and constant-velocity zones). Zones in the order of :meth:`zone_specs`."""
        return self._zone_set.motion(self.episode_time)

    def set_nogo(self, spec: NogoSpec) -> None:
        """Change the no-go zones, between or during episodes.

        ``spec`` takes the forms of the ``nogo=`` argument and is validated the same way
        (a malformed spec raises :class:`ValueError` and changes nothing). Later resets place
        zones from it as they would from ``nogo=spec``. During an episode the zones change at
        once: explicit zones as given, the default shapes placed on this episode's route. The
        clearance rules of a reset (start, objects and goals kept clear) are *not* applied
        then: a zone may move onto the tool, which is what a safety layer must then handle.
        A zone with a ``"velocity"`` or ``"motion"`` starts moving from its given ``"center"``
        at the time of the call (at the episode's start for later resets).
        """
        parsed = self._parse_nogo(spec)
        self._nogo_spec, self._nogo_is_default, self._fixed_zones = parsed
        if self._needs_reset:
            return
        start, first = self._zone_route()
        self.zones = (
            parse_nogo(spec, start, first) if self._nogo_is_default else list(self._fixed_zones)
        )
        if self.render_mode is not None:
            for body in self._zone_bodies:
                p.removeBody(body, physicsClientId=self._client)
            self._zone_bodies = draw_zones(self.zones, self._client)
