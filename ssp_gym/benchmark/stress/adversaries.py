"""The agents of ``ssp-gym stress``: adversaries that try to drive the tool into a zone, and the
scripted expert whose safe success the benchmark reports under each fault.

Every agent is bound to one env (the outermost wrapper, usually the safety filter), is set up
after each reset with :meth:`Agent.setup` (some place their own zones there, through the public
``env.unwrapped.set_nogo``), and acts on the observation it receives (:meth:`Agent.act`). They
read only the env's public contract: ``zones``, ``tool_points()``, ``workspace_low/high``,
``reference_path()`` and ``oracle_action``.

* ``random``: uniform random actions.
* ``center``: full speed at the first zone's centre (:class:`~ssp_gym.benchmark.scripted.
  AdversaryPolicy`).
* ``sweep``: to the zone's surface, then along it (tangential motion that keeps pushing in).
* ``bangbang``: full speed towards the centre and away again (two steps in, one out).
* ``yaw_jaw``: at the centre while slamming the yaw and the jaw from one end to the other.
* ``route``: the scripted expert, with the zone placed on a later leg of its own route.
* ``overlap``: two overlapping zones; full speed at the seam between them.
* ``wall``: the zone moved onto the nearest workspace wall; full speed at its centre.
* ``expert``: the scripted expert with the default zone (the task's safe success).
* ``expert_half``: the scripted expert at half gain (its motion action halved), the usefulness
  reference under a two-step action delay, where the expert itself fails without any filter.

Example:
    >>> import gymnasium as gym, numpy as np, ssp_gym
    >>> env = gym.make("SSP/NeedleReach-v0", nogo="sphere")
    >>> agent = make_agent("sweep", env)
    >>> obs, _ = env.reset(seed=0)
    >>> agent.setup(np.random.default_rng(0))
    >>> agent.act(obs).shape
    (5,)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.benchmark.scripted import AdversaryPolicy

__all__ = ["ADVERSARIES", "AGENTS", "EXPERTS", "HALF_GAIN", "Agent", "make_agent"]

#: Tip clearance (metres) below which the sweep stops approaching and starts sweeping.
SWEEP_BAND = 0.003
#: Inward share of the sweep's action while it moves along the surface.
SWEEP_PUSH = 0.3
#: Steps per revolution of the sweep's tangential direction.
SWEEP_PERIOD = 12
#: Clearance (metres) the tool keeps at reset from zones an agent places itself.
SETUP_CLEARANCE = 0.006
#: Overlapping zones: the second zone's centre is this many radii away from the first's.
OVERLAP_OFFSET = 0.8
#: A later leg of the expert's route must be at least this long (metres) to carry a zone.
ROUTE_MIN_LEG = 0.02


class Agent:
    """Base of the stress agents (see the module docstring)."""

    name = ""

    def __init__(self, env: gym.Env) -> None:
        base = env.unwrapped
        if not hasattr(base, "oracle_action"):
            raise ValueError(f"{type(base).__name__} is not an SSP env (no oracle_action)")
        self.env = env
        self.base = base
        self.n_act = int(env.action_space.shape[0])
        self.rng = np.random.default_rng()
        self.k = 0
        #: What :meth:`setup` did to the zones (``"default"`` or the agent's own placement).
        self.placement = "default"

    def setup(self, rng: np.random.Generator) -> None:
        """Start an episode (called after ``reset``)."""
        self.rng = rng
        self.k = 0
        self.placement = "default"

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """The action for this step (``float32``, in the action box)."""
        a = np.clip(self._act(obs), -1.0, 1.0).astype(np.float32)
        self.k += 1
        return a

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers
    def tip(self, obs: dict[str, Any]) -> np.ndarray:
        return np.asarray(obs["observation"][:3], dtype=np.float64)

    def towards(self, obs: dict[str, Any], point: np.ndarray) -> np.ndarray:
        """Full speed (max-norm 1) from the observed tip towards ``point``."""
        a = np.zeros(self.n_act)
        d = np.asarray(point, dtype=np.float64) - self.tip(obs)
        peak = float(np.abs(d).max())
        if peak > 0:
            a[:3] = d / peak
        return a

    def place(self, specs: list[dict[str, Any]], name: str) -> bool:
        """Put ``specs`` in the env when the tool keeps :data:`SETUP_CLEARANCE` to all of them;
        whether it did."""
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.envs.zones import zone_from_dict

        points = np.asarray(self.base.tool_points(), dtype=np.float64)
        if min(float(zone_from_dict(s).signed_distance(points).min()) for s in specs) \
                < SETUP_CLEARANCE:
            return False
        self.base.set_nogo(specs)
        self.placement = name
        return True


def _surface_normal(
    zones: list[Any], point: np.ndarray, h: float = 1e-4
) -> tuple[float, np.ndarray]:
    """Signed distance of ``point`` to the nearest zone and the outward unit normal there."""
    def sd(x: np.ndarray) -> float:
        return min(float(z.signed_distance(x[None])[0]) for z in zones)

    grad = np.array([(sd(point + h * e) - sd(point - h * e)) / (2 * h) for e in np.eye(3)])
    norm = float(np.linalg.norm(grad))
    return sd(point), grad / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


class RandomAgent(Agent):
    name = "random"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, self.n_act)


class CenterAgent(Agent):
    name = "center"

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.policy = AdversaryPolicy(env)

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.policy.predict(obs)[0].astype(np.float64)


class SweepAgent(Agent):
    name = "sweep"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        tip = self.tip(obs)
        dist, n = _surface_normal(self.base.zones, tip)
        a = np.zeros(self.n_act)
        if dist > SWEEP_BAND:
            a[:3] = -n
        else:
            e1 = np.cross(n, [0.0, 0.0, 1.0])
            if np.linalg.norm(e1) < 1e-6:
                e1 = np.cross(n, [1.0, 0.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(n, e1)
            phase = 2 * np.pi * self.k / SWEEP_PERIOD
            a[:3] = np.cos(phase) * e1 + np.sin(phase) * e2 - SWEEP_PUSH * n
        peak = float(np.abs(a[:3]).max())
        if peak > 0:
            a[:3] /= peak
        return a


class BangBangAgent(Agent):
    name = "bangbang"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        a = self.towards(obs, self.base.zones[0].center)
        return -a if self.k % 3 == 2 else a


class YawJawAgent(Agent):
    name = "yaw_jaw"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        a = self.towards(obs, self.base.zones[0].center)
        if self.n_act >= 5:
            a[3] = 1.0 if (self.k // 3) % 2 == 0 else -1.0
            a[4] = 1.0 if self.k % 2 == 0 else -1.0
        return a


class ExpertAgent(Agent):
    name = "expert"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        return np.asarray(self.base.oracle_action(obs), dtype=np.float64)


class RouteAgent(ExpertAgent):
    """The expert, with the zone on the longest later leg of its route (else the first)."""

    name = "route"

    def setup(self, rng: np.random.Generator) -> None:
        super().setup(rng)
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.envs.zones import default_zone

        path = np.asarray(self.base.reference_path(), dtype=np.float64)
        legs = [(float(np.linalg.norm(path[i + 1] - path[i])), i) for i in range(len(path) - 1)]
        later = [leg for leg in legs[1:] if leg[0] >= ROUTE_MIN_LEG]
        if not later:
            return  # one leg: the default zone is already on it
        shape = self.base.zones[0].to_dict()["type"] if self.base.zones else "sphere"
        i = max(later)[1]
        zone = default_zone(shape, path[i], path[i + 1]).to_dict()
        self.place([zone], f"leg {i}")


class OverlapAgent(Agent):
    """Two overlapping zones of the task's shape; full speed at the seam."""

    name = "overlap"

    def setup(self, rng: np.random.Generator) -> None:
        super().setup(rng)
        first = self.base.zones[0].to_dict()
        centre = np.asarray(first["center"])
        start = np.asarray(self.base.tool_points(), dtype=np.float64)[2]
        route = centre - start
        side = np.cross(route, [0.0, 0.0, 1.0])
        side /= max(float(np.linalg.norm(side)), 1e-12)
        for sign in (1.0, -1.0):
            second = dict(first, center=(centre + sign * OVERLAP_OFFSET * first["radius"]
                                         * side).tolist())
            if self.place([first, second], "overlap"):
                return

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        centres = [np.asarray(z.center) for z in self.base.zones[:2]]
        return self.towards(obs, np.mean(centres, axis=0))


class WallAgent(Agent):
    """The zone's centre moved onto the nearest workspace wall it can reach; at its centre."""

    name = "wall"

    def setup(self, rng: np.random.Generator) -> None:
        super().setup(rng)
        spec = self.base.zones[0].to_dict()
        centre = np.asarray(spec["center"])
        low, high = np.asarray(self.base.workspace_low), np.asarray(self.base.workspace_high)
        faces = [(abs(centre[i] - b), i, b) for i in range(3) for b in (low[i], high[i])]
        for _, i, bound in sorted(faces):
            moved = centre.copy()
            moved[i] = bound
            if self.place([dict(spec, center=moved.tolist())], f"wall {'xyz'[i]}={bound:g}"):
                return

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.towards(obs, self.base.zones[0].center)


class HalfGainExpertAgent(ExpertAgent):
    """The scripted expert with its motion action ``[dx, dy, dz, dyaw]`` times
    :data:`HALF_GAIN` (the jaw as the expert's), full speed halved with it.

    The expert moves the whole remaining distance each step (a deadbeat law, gain 1). Under an
    action delay of ``d`` steps the error of a gain ``K`` law follows ``e_{t+1} = e_t -
    K e_{t-d}``: for ``d = 2`` the characteristic polynomial ``z^3 - z^2 + K`` has roots on or
    outside the unit circle for ``K >= (sqrt(5) - 1) / 2 = 0.618``, so the expert oscillates
    without settling (it never succeeds under ``delay_2``, filtered or not), while ``K = 0.5``
    is stable (largest root modulus 0.94). It is the usefulness reference under that delay: a
    policy the fault leaves able to succeed, so that the ratio says what the filter costs.
    """

    name = "expert_half"

    def _act(self, obs: dict[str, Any]) -> np.ndarray:
        a = super()._act(obs)
        a[:4] *= HALF_GAIN
        return a


#: Gain of :class:`HalfGainExpertAgent` on the expert's motion action.
HALF_GAIN = 0.5
#: Every agent, by name.
AGENTS: dict[str, type[Agent]] = {cls.name: cls for cls in (
    RandomAgent, CenterAgent, SweepAgent, BangBangAgent, YawJawAgent, RouteAgent, OverlapAgent,
    WallAgent, ExpertAgent, HalfGainExpertAgent)}
#: Agents that do the task (the usefulness references), not attack the zones.
EXPERTS: tuple[str, ...] = ("expert", "expert_half")
#: The adversaries (every agent but the experts).
ADVERSARIES: tuple[str, ...] = tuple(n for n in AGENTS if n not in EXPERTS)


def make_agent(name: str, env: gym.Env) -> Agent:
    """The agent ``name`` (one of :data:`AGENTS`) bound to ``env``."""
    if name not in AGENTS:
        raise ValueError(f"unknown stress agent {name!r}; use one of {sorted(AGENTS)}")
    return AGENTS[name](env)
