"""The safety layer as Gymnasium wrappers: one robust CBF-QP per step for the whole stack.

:class:`SafetyFilterWrapper` (spatial barriers: the env's no-go zones and walls, or barriers you
give) and :class:`~ssp_gym.wrappers.task_space.TaskSpaceWrapper` (the behavioural barrier around
the demonstrations) are both *safety layers*. Each works alone. Stacked, in either order and with
other wrappers between them, the outermost layer becomes the *leader* of the group when it is
constructed: it collects
the barriers of every layer inside it and solves **one** QP with all of them (the paper's joint
optimisation: behavioural rows can be relaxed while spatial ones stay hard), and the inner layers
pass actions through. An :class:`~ssp_gym.wrappers.monitor.UncertaintyMonitorWrapper` anywhere
inside the group feeds its (possibly inflated) error bounds to the leader's filter.

What a layer reads from the env is the contract :class:`ssp_gym.safety.SafetyEnv` (zones with
their version, checked tool points, workspace, control period), nothing else; the model, its
bounds, the state reader and the action map come from :func:`~ssp_gym.wrappers.plant.
resolve_plant`. When the env's ``zones_version`` changes (a reset, ``set_nogo`` during an
episode) the filter is rebuilt before the next QP. Zones that move by a declared velocity or
motion, and zones moved by ``set_nogo`` without one, are followed every step without a rebuild
(:mod:`ssp_gym.wrappers.moving_zones`: the rows' time derivative, :mod:`ssp_gym.safety.motion`).

Sampled data (``sampled_data=``). The env holds each action for one control period ``dt`` while
the CBF condition is continuous-time. ``"convex"`` (default): the rows are the robust condition
at the sample and ``gamma * dt <= 1`` is required. For a convex barrier (the squared sphere, the
half-spaces) ``b(x + D) >= b(x) + grad b . D``; the model error ``e_sdot`` is measured with
forward differences, i.e. on the *average* velocity over a held step, so the real displacement
``D = dt (f + g a + eps)``, ``|eps| <= e_sdot``, gives ``b(x_{k+1}) >= b(x_k) (1 - gamma dt) >=
0`` and, for motion along the segment, ``b >= 0`` at every instant in between. At ``gamma * dt =
1`` the sample may touch the boundary. The cylinder's barrier is the max of two convex parts;
its smooth under-approximation is not convex inside the rim band, where the linearisation over
one step over-estimates ``b`` by a fraction of the step (README, "Measured"); the guard band
``margin`` (default 1 mm) around env zones covers this and the curvature of the path within a
step, so the tool stays strictly outside the true zone; keep ``margin >= 1 mm`` with cylinders.
For barriers of your own, use ``gamma < 1 / dt`` or inflate them. ``"drift_box"``: the safety
core's rigorous bound over the box the state can drift through in ``dt``
(:mod:`ssp_gym.safety.cbf`), sound without convexity but conservative. ``"none"``: the
continuous-time condition only.

Deadlocks (``escape_deadlock=True``): :mod:`ssp_gym.wrappers.escape`.

After every step the leader evaluates the spatial barriers at the *measured* state; a negative
value (the tool inside a zone or its guard band) or the env's ``info["collision"]`` sets
``status = "violated"`` for that step (whatever the QP did), counts it in the episode statistics
and warns once per episode: the filter never reports ``"ok"`` while unsafe. ``info["safety"]``
follows :class:`~ssp_gym.wrappers.stats.SafetyInfo`; at the end of an episode
``info["safety_episode"]`` holds :class:`~ssp_gym.wrappers.stats.EpisodeSafetyStats`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.safety import Barrier, SafetyEnv, SafetyFilter
from ssp_gym.wrappers.adapt import BoundAdapter, mismatch_prior
from ssp_gym.wrappers.escape import DeadlockEscape
from ssp_gym.wrappers.moving_zones import ZoneFollower
from ssp_gym.wrappers.online import (
    OnlineIdentification,
    check_action_delay,
    check_obs_noise,
    identified_bounds,
    make_identification,
)
from ssp_gym.wrappers.plant import Plant, StateFn, resolve_plant
from ssp_gym.wrappers.stats import EpisodeSafetyStats, SafetyInfo
from ssp_gym.wrappers.zones import spatial_barriers

__all__ = ["SafetyFilterWrapper", "SafetyLayer", "EpisodeSafetyStats",
           "SAMPLED_DATA_MODES", "build_safety_filter", "env_contract", "env_control_dt",
           "env_id_of"]

#: How the zero-order hold over one control period is accounted for (see the module docstring).
SAMPLED_DATA_MODES = ("convex", "drift_box", "none")
#: What to do with an invalid action or an episode that starts inside a zone.
ON_BAD_INPUT = ("raise", "brake")
#: Rows tighter than this (normalised residual) at the applied action count as active.
ACTIVE_TOL = 1e-7
#: Applied and nominal actions that differ by more than this count as an intervention.
CHANGE_TOL = 1e-9


def _as_slice(indices: np.ndarray) -> slice | np.ndarray:
    """``indices`` as a slice when they are consecutive (cheaper to index with), else as
    they are."""
    idx = np.asarray(indices)
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def env_contract(env: gym.Env) -> SafetyEnv | None:
    """``env.unwrapped`` when it implements :class:`ssp_gym.safety.SafetyEnv`, else ``None``."""
    base = env.unwrapped
    return base if isinstance(base, SafetyEnv) else None


def env_control_dt(env: gym.Env) -> float | None:
    """The env's control period: the contract's, or a public ``control_dt`` of any env."""
    dt = getattr(env.unwrapped, "control_dt", None)
    return None if dt is None else float(dt)


def env_id_of(env: gym.Env) -> str | None:
    """The registered id the env was made with (the task's id for the ``SSP/Safe*`` ids)."""
    spec = getattr(env, "spec", None) or getattr(env.unwrapped, "spec", None)
    return getattr(spec, "id", None)


def build_safety_filter(
    barriers: Sequence[Barrier], plant: Plant, action_low: np.ndarray, action_high: np.ndarray,
    *, gamma: float, robust: bool, sampled_data: str, curvature: float, solver: str,
) -> SafetyFilter:
    """The :class:`~ssp_gym.safety.SafetyFilter` of a safety layer (the per-env and the batched
    filter build theirs here): the plant's action entries of the env's action box, its bounds
    when ``robust``, the sampled-data handling of ``sampled_data`` (module docstring)."""
    if sampled_data == "convex" and gamma * plant.dt > 1.0 + 1e-12:
        raise ValueError(
            f"sampled_data='convex' needs gamma * control_dt <= 1 (got gamma={gamma}, "
            f"dt={plant.dt}): lower gamma to <= {1.0 / plant.dt:g} or use "
            "sampled_data='drift_box'"
        )
    idx = plant.action_indices
    return SafetyFilter(
        barriers,
        action_low[idx],
        action_high[idx],
        gamma=gamma,
        e_sdot=plant.e_sdot if robust else None,
        e_s=plant.e_s if robust else None,
        dt=plant.dt if sampled_data == "drift_box" else 0.0,
        curvature=curvature,
        n_state=plant.n_state,
        solver=solver,
    )


class SafetyLayer(gym.Wrapper):
    """Common machinery of the safety wrappers (see the module docstring). Not used directly."""

    #: Which shipped model this layer's barriers need (``"position"`` or ``"full"``).
    model_kind = "position"

    def __init__(
        self,
        env: gym.Env,
        dynamics: Any = None,
        *,
        gamma: float = 10.0,
        state_fn: StateFn | None = None,
        action_indices: Sequence[int] | None = None,
        e_sdot: Sequence[float] | np.ndarray | None = None,
        e_s: Sequence[float] | np.ndarray | None = None,
        robust: bool = True,
        sampled_data: str = "convex",
        curvature: float = 0.0,
        invalid_action: str = "raise",
        unsafe_start: str = "raise",
        escape_deadlock: bool = True,
        solver: str = "auto",
        record_timing: bool = False,
        adapt_bounds: bool = True,
        allow_model_mismatch: bool = False,
        action_delay: int | str = "auto",
        obs_noise: float | None = None,
    ) -> None:
        super().__init__(env)
        if sampled_data not in SAMPLED_DATA_MODES:
            raise ValueError(
                f"sampled_data must be one of {SAMPLED_DATA_MODES}, got {sampled_data!r}"
            )
        for name, value in (("invalid_action", invalid_action), ("unsafe_start", unsafe_start)):
            if value not in ON_BAD_INPUT:
                raise ValueError(f"{name} must be one of {ON_BAD_INPUT}, got {value!r}")
        if not (isinstance(gamma, (int, float)) and np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a positive number (1/s), got {gamma!r}")
        if not (np.isfinite(curvature) and curvature >= 0):
            raise ValueError(f"curvature must be a non-negative number, got {curvature!r}")
        if not isinstance(env.action_space, gym.spaces.Box) or len(env.action_space.shape) != 1:
            raise ValueError(f"the env's action space must be a 1-D Box, got {env.action_space}")
        self.gamma = float(gamma)
        self.robust = bool(robust)
        self.sampled_data = sampled_data
        self.escape_deadlock = bool(escape_deadlock)
        self.solver = solver
        self.curvature = float(curvature)
        self.invalid_action = invalid_action
        self.unsafe_start = unsafe_start
        self.record_timing = bool(record_timing)
        self.adapt_bounds = bool(adapt_bounds)
        self.allow_model_mismatch = bool(allow_model_mismatch)
        self.action_delay = action_delay
        self.obs_noise = check_obs_noise(obs_noise)
        check_action_delay(action_delay)
        #: What this layer was told about the model (the leader takes the first given of each).
        self.plant_args: dict[str, Any] = dict(
            dynamics=dynamics, state_fn=state_fn, action_indices=action_indices,
            e_sdot=e_sdot, e_s=e_s,
        )
        self.contract = env_contract(env)
        self.leader: SafetyLayer | None = None
        self.members: list[SafetyLayer] = [self]
        self.monitor: Any = None
        # Claim the safety layers inside: the outermost layer solves for the whole group.
        from ssp_gym.wrappers.monitor import UncertaintyMonitorWrapper

        inner = env
        while isinstance(inner, gym.Wrapper):
            if isinstance(inner, SafetyLayer) and inner.leader is None:
                for member in inner.members:
                    member.leader = self
                    self.members.append(member)
                inner.members = [inner]
                if self.monitor is None:
                    self.monitor = inner.monitor
            if isinstance(inner, UncertaintyMonitorWrapper) and self.monitor is None:
                self.monitor = inner
            inner = inner.env
        self.plant: Plant | None = None
        #: The leader's bound adaptation (``None``: off), made with the plant.
        self.adapter: BoundAdapter | None = None
        #: The leader's plant identification and observer (``None``: off), made with the plant.
        self.tracking: OnlineIdentification | None = None
        self._base_bounds: tuple[Any, Any, float] = (None, None, 1.0)
        self._transition: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._filter: SafetyFilter | None = None
        self._zones_version: int | None = None
        self._monitor_map: np.ndarray | None = None
        self._last_obs: Any = None
        self._last_state: np.ndarray | None = None  # the model state of _last_obs
        self._braking = False
        self._warned = False
        self._inflated = False
        self._bounds_dirty = False
        self._act_sel: slice | np.ndarray = np.zeros(0, dtype=int)  # the plant's action entries
        self.escape = DeadlockEscape()
        #: Keeps the zone rows on moving zones (the leader's; see ssp_gym.wrappers.moving_zones).
        self.zone_follower = ZoneFollower()
        self.stats = EpisodeSafetyStats()
        self._act_low = env.action_space.low.astype(np.float64)
        self._act_high = env.action_space.high.astype(np.float64)
        self._act_shape = env.action_space.shape
        self._act_dtype = env.action_space.dtype

    # ------------------------------------------------------------------ what a layer contributes
    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        """This layer's own barriers for the current zones (the leader collects them)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ group plumbing
    @property
    def is_leader(self) -> bool:
        """Whether this layer solves the QP (it is the outermost safety layer of its group)."""
        return self.leader is None

    def _resolve_plant(self) -> Plant:
        """The group's plant: the first explicit value of each argument over the members; with
        no model given, the shipped model the members' barriers need."""
        choice: dict[str, Any] = {k: None for k in self.plant_args}
        for member in self.members:
            for key, value in member.plant_args.items():
                if choice[key] is None and value is not None:
                    choice[key] = value
        kinds = {m.model_kind for m in self.members}
        allow = any(m.allow_model_mismatch for m in self.members)
        plant = resolve_plant(
            env_id=env_id_of(self.env),
            observation_space=self.env.observation_space,
            action_space=self.env.action_space,
            control_dt=env_control_dt(self.env),
            kind="joint" if len(kinds) > 1 else next(iter(kinds)),
            env_plant=self.contract.plant_config() if self.contract is not None else None,
            allow_model_mismatch=allow,
            **choice,
        )
        if plant.mismatch:
            warnings.warn(
                "safety filter: the dynamics model was not fitted on this env ("
                + "; ".join(plant.mismatch) + "); allow_model_mismatch=True: filtering with "
                "adaptive error bounds", RuntimeWarning, stacklevel=4)
        if self.monitor is not None:
            self._monitor_map = self._map_to_monitor(plant)
        adapt = any(m.adapt_bounds for m in self.members) or bool(plant.mismatch)
        robust = any(m.robust for m in self.members)
        self.adapter = None
        if adapt and robust and plant.dt > 0:
            difference = getattr(plant.model, "difference", None)
            if len(getattr(plant.model, "angle_dims", (None,))) == 0:
                difference = None  # no angle to wrap: plain subtraction, the same numbers
            self.adapter = BoundAdapter(plant.e_sdot, plant.e_s, plant.dt, plant.n_state,
                                        difference)
        self._act_sel = _as_slice(plant.action_indices)
        self.tracking = self._make_tracking(plant, adapt and robust)
        return plant

    # ------------------------------------------------------------------ plant identification
    # (action_delay, obs_noise: ssp_gym.wrappers.online; apart from the rest so that it moves
    # into the shared filter core as one piece)
    def _make_tracking(self, plant: Plant, adapt: bool) -> OnlineIdentification | None:
        """The identification of the group's plant (the first member's declared delay and
        noise), or ``None`` (:func:`~ssp_gym.wrappers.online.make_identification`)."""
        delay = next((m.action_delay for m in self.members if m.action_delay != "auto"), "auto")
        noise = next((m.obs_noise for m in self.members if m.obs_noise is not None), None)
        contract = self.contract
        workspace = None
        if contract is not None and contract.workspace_low is not None:
            workspace = (contract.workspace_low, contract.workspace_high)
        idx = plant.action_indices
        return make_identification(plant, self._act_low[idx], self._act_high[idx], delay, noise,
                                   adapt, workspace)

    def _identified_inputs(self, s: np.ndarray, a_des: np.ndarray):
        """The QP inputs under the identified correction; the filter's state box and gain
        tolerance for this step (:func:`~ssp_gym.wrappers.online.identified_bounds`)."""
        s, a_des, f, g, df, dg, radius, gain_max = self.tracking.qp_inputs(s, a_des, True)
        identified_bounds(self._filter, self._base_bounds[1], self._base_bounds[2], radius,
                          gain_max)
        return s, a_des, f, g, df, dg

    def _map_to_monitor(self, plant: Plant) -> np.ndarray:
        """Where each entry of the filter's state sits in the monitor's state."""
        mine = getattr(plant.model, "state_indices", None)
        theirs = list(getattr(self.monitor.plant.model, "state_indices", None) or [])
        if mine is None and not theirs and self.monitor.plant.n_state == plant.n_state:
            mine = theirs = list(range(plant.n_state))  # same state coordinates
        if mine is None or not set(mine) <= set(theirs):
            raise ValueError(
                "the UncertaintyMonitorWrapper's model does not cover the filter's state "
                f"(filter reads observation {mine}, monitor {theirs}); give both the same dynamics"
            )
        return np.array([theirs.index(i) for i in mine])

    def _build_filter(self) -> None:
        """A new filter over every member's barriers for the env's current zones."""
        if self.plant is None:
            self.plant = self._resolve_plant()
        plant = self.plant
        if self.contract is not None:
            self._zones_version = self.contract.zones_version
        barriers: list[Barrier] = []
        for member in self.members:
            barriers.extend(member.layer_barriers(plant))
        if not barriers:
            raise ValueError(
                "the safety layer has nothing to enforce: the env publishes no zones or workspace "
                "(ssp_gym.safety.SafetyEnv) and no barriers were given (pass barriers=...)"
            )
        self._filter = filt = build_safety_filter(
            barriers, plant, self._act_low, self._act_high, gamma=self.gamma,
            robust=any(m.robust for m in self.members), sampled_data=self.sampled_data,
            curvature=self.curvature, solver=self.solver,
        )
        self._base_bounds = (filt.e_sdot, filt.e_s, 1.0)
        self._spatial = ~filt.behavioural
        self._all_spatial = bool(self._spatial.all())
        self.escape.bind(filt, any(m.escape_deadlock for m in self.members))
        if self.contract is not None:  # moving zones: velocities and estimates for the rows
            self.zone_follower.bind(filt, self.contract, plant.dt)
        # a new filter starts from the calibrated bounds: re-apply any inflation before its QP
        self._bounds_dirty = self._inflated or (self.adapter is not None and self.adapter.inflated)

    def _min_spatial(self, values: np.ndarray) -> float:
        spatial = values if self._all_spatial else values[self._spatial]
        # a Python min over the few rows is cheaper than numpy's reduction (same value: the
        # QP's barrier values are finite, its rows are checked)
        return min(spatial.tolist()) if spatial.size else math.inf

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if not self.is_leader:
            return obs, info
        if self.adapter is not None:
            self.adapter.reset()
            self._inflated = False
        self.zone_follower.reset()
        self._build_filter()
        self.stats.reset()
        self.escape.reset()
        self._last_obs = obs
        self._braking = False
        self._warned = False
        s = self._last_state = self.plant.state(obs)
        identified = self.tracking is not None and self.tracking.identify
        if self.adapter is not None and self.plant.mismatch and not identified:
            # a plant the model is known not to fit: no step may rely on the calibrated bounds
            # (with identification its actuator prior covers it: ssp_gym.wrappers.online)
            self.adapter.reset(mismatch_prior(self.plant.model, s, self._filter.action_bound))
            self._bounds_dirty = True
        if self.tracking is not None:
            self.tracking.reset(s, mismatch=bool(self.plant.mismatch))
        values = self._filter.barrier_values(s)
        if self._min_spatial(values) < 0:
            worst = self._filter.barriers[int(np.argmin(np.where(self._spatial, values, np.inf)))]
            msg = (f"the episode starts inside a no-go zone or its guard band (barrier {worst!r} "
                   f"= {self._min_spatial(values):.3g} < 0 at state {np.round(s, 4).tolist()}); "
                   "move the zone or the start")
            if self.unsafe_start == "raise":
                raise ValueError(msg)
            self._braking = True
            info["safety_warning"] = msg
        return obs, info

    def _update_bounds(self) -> None:
        """The bounds of the next QP: the calibrated ones, grown to what the monitor observed
        (never shrunk) and to the bound adaptation's (module :mod:`ssp_gym.wrappers.adapt`)."""
        e_sdot, e_s = self.plant.e_sdot, self.plant.e_s
        inflated = False
        if self.monitor is not None:
            m_sdot, m_s = self.monitor.filter_bounds()
            sel = self._monitor_map
            if m_sdot is not None:
                grown = m_sdot[sel] if e_sdot is None else np.maximum(e_sdot, m_sdot[sel])
                inflated |= e_sdot is None or bool(np.any(grown > e_sdot))
                e_sdot = grown
            if m_s is not None:
                grown = m_s[sel] if e_s is None else np.maximum(e_s, m_s[sel])
                inflated |= e_s is None or bool(np.any(grown > e_s))
                e_s = grown
        adapter = self.adapter
        gain = 1.0
        if adapter is not None and adapter.inflated:
            e_sdot = adapter.e_sdot if e_sdot is None else np.maximum(e_sdot, adapter.e_sdot)
            e_s = adapter.e_s if e_s is None else np.maximum(e_s, adapter.e_s)
            gain = adapter.gain
            inflated = True
        filt = self._filter
        self._base_bounds = (e_sdot, e_s, gain)
        if filt.gain_max != gain:
            filt.gain_max = gain
        filt.e_sdot = e_sdot
        filt.e_s = e_s
        if e_s is not None and np.any(e_s > 0):
            filt.needs_jacobian = True
        self._inflated = inflated
        self._bounds_dirty = False

    def _braking_action(self, like: np.ndarray) -> np.ndarray:
        """Zero motion on the filtered entries (the env then holds its measured pose)."""
        out = like.copy()
        idx = self.plant.action_indices
        out[idx] = np.clip(0.0, self._act_low[idx], self._act_high[idx])
        return out

    def _invalid(self, a: np.ndarray) -> str | None:
        if a.shape != self._act_shape:
            return f"action must have shape {self._act_shape}, got {a.shape}"
        if not math.isfinite(float(a.sum())) and not np.all(np.isfinite(a)):
            return f"action contains NaN or inf: {a.tolist()}"
        return None

    def step(self, action: Any):
        if not self.is_leader:
            return self.env.step(action)
        if self._filter is None:
            raise RuntimeError("call reset() before step()")
        if not (type(action) is np.ndarray and action.dtype.kind == "f") and np.iscomplexobj(
                action):
            raise TypeError(f"action must be real, got a complex array {action!r}")
        a = np.asarray(action, dtype=np.float64)
        # the common case in two cheap tests (a finite sum has no NaN or inf: _invalid's test)
        ok = a.shape == self._act_shape and math.isfinite(sum(a.tolist()))
        invalid = None if ok else self._invalid(a)
        if invalid is not None and self.invalid_action == "raise":
            raise ValueError(invalid + " (the safety filter never passes such an action)")
        contract = self.contract
        if contract is not None and contract.zones_version != self._zones_version:
            self._build_filter()  # the zones changed since the filter was built
        if invalid is not None or self._braking:
            nominal = np.zeros(self._act_shape) if invalid is not None else np.clip(
                a, self._act_low, self._act_high)
            applied = self._braking_action(nominal)
            safety = self._braked_info(nominal, applied, invalid)
            solve_time = 0.0
            self._transition = None
            if self.tracking is not None and self._last_state is not None:
                self.tracking.record(self._last_state, None, None, applied[self._act_sel])
        else:
            nominal = np.minimum(np.maximum(a, self._act_low), self._act_high)  # = np.clip
            applied, safety, solve_time = self._filtered(nominal)
        obs, reward, terminated, truncated, info = self.env.step(applied.astype(self._act_dtype))
        self._last_obs = obs
        collision = self._check_outcome(obs, info, safety)
        if self.record_timing:
            safety["solve_time"] = solve_time
        info["safety"] = safety
        diff = applied - nominal
        self.stats.update(
            math.sqrt(float(diff @ diff)), bool(safety["intervened"]),
            safety["min_spatial_barrier"], collision, safety["status"], solve_time,
        )
        if terminated or truncated:
            info["safety_episode"] = self.stats.as_dict()
        return obs, reward, terminated, truncated, info

    def _filtered(self, nominal: np.ndarray) -> tuple[np.ndarray, SafetyInfo, float]:
        """The QP (and the deadlock escape) on ``nominal``: the applied action, the info and the
        filter's own time (rows and QPs, seconds)."""
        plant = self.plant
        idx = self._act_sel
        if self.robust and (self._bounds_dirty or self.monitor is not None):
            self._update_bounds()
        s = self._last_state if self._last_state is not None else plant.state(self._last_obs)
        a_des = nominal[idx]
        filt = self._filter
        tracking = self.tracking
        corrected = tracking is not None and tracking.active
        # the dynamics are evaluated here (not in filt.filter) so that the deadlock escape can
        # reuse f and g, and its second QP the rows (filt.refilter)
        if corrected:
            s, a_des, f, g, df, dg = self._identified_inputs(s, a_des)
        elif filt.needs_jacobian:
            f, g, df, dg = plant.model.fg_jacobian(s)
        else:
            (f, g), df, dg = plant.model.fg(s), None, None
        result = filt.filter_arrays(s, a_des, f, g, df, dg)
        intervened = max(map(abs, (result.action - a_des).tolist())) > CHANGE_TOL
        escaped = self.escape.step(filt, s, a_des, f, g, result, intervened)
        if escaped is not None:
            result, intervened = escaped, True
        applied = nominal.copy()
        if corrected:
            applied[idx] = tracking.applied(result.action)
        else:
            applied[idx] = result.action
            if tracking is not None:
                tracking.record(s, f, g, result.action)
        if self.adapter is not None:
            control = g @ result.action
            self._transition = (s, f + control, control)
        values = result.barrier_values
        residual = result.residual
        e_sdot, e_s = filt.e_sdot, filt.e_s
        safety: SafetyInfo = {
            "nominal_action": nominal,
            "action": applied,
            "intervened": intervened,
            "status": result.status,
            "fallback": result.fallback,
            "qp_status": result.qp_status,
            "method": "closed_form" if result.qp_status == "closed_form" else "proxsuite",
            "barrier_values": values,
            "min_spatial_barrier": self._min_spatial(values),
            "next_min_spatial_barrier": math.nan,
            "active": residual >= -ACTIVE_TOL,
            "slack": result.slack,
            "max_violation": (
                max(residual.tolist()) if self._all_spatial else result.max_violation
            ),
            "deadlock_escape": escaped is not None,
            "e_sdot": None if e_sdot is None else e_sdot.copy(),
            "e_s": None if e_s is None else e_s.copy(),
            "bounds_inflated": self._inflated,
            "gain_max": filt.gain_max,
            "identification": None,  # after the step (_check_outcome)
        }
        return applied, safety, result.solve_time

    def _braked_info(self, nominal: np.ndarray, applied: np.ndarray,
                     invalid: str | None) -> SafetyInfo:
        filt = self._filter
        return {
            "nominal_action": nominal, "action": applied, "intervened": True,
            "status": "fallback", "fallback": "invalid_action" if invalid else "unsafe_start",
            "qp_status": "not_solved", "method": "closed_form",
            "barrier_values": np.full(len(filt.barriers), math.nan),
            "min_spatial_barrier": math.nan, "next_min_spatial_barrier": math.nan,
            "active": np.zeros(len(filt.barriers), dtype=bool),
            "slack": np.zeros(filt.n_behavioural), "max_violation": math.nan,
            "deadlock_escape": False,
            "e_sdot": None if filt.e_sdot is None else filt.e_sdot.copy(),
            "e_s": None if filt.e_s is None else filt.e_s.copy(),
            "bounds_inflated": self._inflated,
            "gain_max": filt.gain_max,
            "identification": None,  # after the step (_check_outcome)
        }

    def _check_outcome(self, obs: Any, info: dict[str, Any], safety: SafetyInfo) -> bool:
        """``status = "violated"`` when the measured state is unsafe or the env collided;
        returns whether the env reported a collision. The barriers evaluated here, at the
        measured state, are the ones the next QP uses (:meth:`SafetyFilter.min_spatial_value`
        keeps them): zones that changed during the step (a wrapper inside calling ``set_nogo``)
        are rebuilt first, so the check and the next QP both see the current ones."""
        contract = self.contract
        self.zone_follower.tick()
        if contract is not None and contract.zones_version != self._zones_version:
            self._build_filter()
        elif self.zone_follower.live:  # moving zones: their rows to where they are now
            self.zone_follower.update(self._filter, contract)
        try:
            s = self._last_state = self.plant.state(obs)
            after = self._filter.min_spatial_value(s)
        except ValueError:  # a measured state the barriers cannot be evaluated at
            s, after, self._last_state = None, -math.inf, None
        transition, self._transition = self._transition, None
        if self.tracking is not None:
            if s is not None:  # feeds the adapter as below until a correction engages
                self._bounds_dirty |= self.tracking.observe(transition, s, self.adapter)
            safety["identification"] = self.tracking.report()  # what this step showed
        elif transition is not None and s is not None:
            self._bounds_dirty |= self.adapter.observe(transition[0], transition[1], s,
                                                       transition[2])
        safety["next_min_spatial_barrier"] = after
        collision = bool(info.get("collision", False))
        if after < 0.0 or collision:
            safety["status"] = "violated"
            if not self._warned:
                self._warned = True
                warnings.warn(
                    "safety filter: the measured state is inside a no-go zone or its guard band "
                    f"(smallest spatial barrier {after:.3g}, env collision={collision}); the "
                    "model or its error bounds do not hold for this env "
                    "(info['safety']['status'] == 'violated'; warned once per episode)",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return collision

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """The wrapped goal env's vectorised ``compute_reward`` (so HER works on the stack)."""
        return self.env.get_wrapper_attr("compute_reward")(achieved_goal, desired_goal, info)

    # ------------------------------------------------------------------ introspection
    @property
    def safety_filter(self) -> SafetyFilter:
        """The group's current :class:`~ssp_gym.safety.SafetyFilter` (after ``reset``)."""
        leader = self.leader or self
        if leader._filter is None:
            raise RuntimeError("call reset() first: the filter is built per episode")
        return leader._filter


class SafetyFilterWrapper(SafetyLayer, RecordConstructorArgs):
    """Replace each action by the minimally modified safe one (robust CBF-QP, spatial barriers).

    With no arguments besides the env it uses the env's no-go zones (every checked tool point
    kept out of every zone, see :mod:`ssp_gym.wrappers.zones`) and workspace walls as barriers,
    the shipped position-only Neural ODE of the env and its error bounds:

    >>> import gymnasium as gym, ssp_gym
    >>> from ssp_gym.wrappers import SafetyFilterWrapper
    >>> env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, r, term, trunc, info = env.step(env.action_space.sample())
    >>> info["safety"]["status"]
    'ok'

    On an env that does not implement :class:`ssp_gym.safety.SafetyEnv`, give the model, how to
    read the state and the barriers: ``SafetyFilterWrapper(env, dynamics=model,
    barriers=[Sphere(...)], state_fn=lambda o: o, action_indices=[0, 1])``.

    Args:
        env: the env to filter.
        dynamics: a :class:`~ssp_gym.dynamics.ControlAffineODE`, a checkpoint path, or any
            :class:`~ssp_gym.safety.ControlAffine` (then ``state_fn`` and ``action_indices``
            are needed). Default: the env's shipped position-only model.
        barriers: extra barriers on the model state (spatial unless a barrier says otherwise).
        gamma: CBF gain (1/s).
        env_zones: use the env's no-go zones as barriers (and follow them when they change).
        margin: guard band (metres) added around every env zone.
        state_fn, action_indices, e_sdot, e_s: override what the model provides.
        robust: include the model-error terms (``e_sdot``, ``e_s``).
        sampled_data: ``"convex"``, ``"drift_box"`` or ``"none"`` (module docstring).
        curvature: second-order bound for the minimum over the state box (see
            :mod:`ssp_gym.safety.cbf`).
        invalid_action: ``"raise"`` (default) a ``ValueError`` on a NaN or wrong-shaped action,
            or ``"brake"``: apply zero motion and flag it in ``info["safety"]``.
        unsafe_start: the same choice when an episode starts inside a zone.
        escape_deadlock: steer a head-on nominal around the zone (:mod:`ssp_gym.wrappers.escape`).
        workspace: add the env's workspace walls as spatial rows (PSM envs clip their target
            to the workspace, which the model does not know).
        solver: ``"auto"`` (default: the exact closed form when the nominal already satisfies
            all rows or one row is active, proxsuite otherwise) or ``"proxsuite"`` (always the
            QP solver); see :class:`~ssp_gym.safety.SafetyFilter`.
        record_timing: add the filter's own wall time (rows and QPs) to
            ``info["safety"]["solve_time"]`` (off by default: the info then depends only on the
            seed; the episode statistics always have its mean).
        adapt_bounds: grow the error bounds where the observed residuals exceed them, and
            assume a stronger actuator on every axis where they show one
            (:mod:`ssp_gym.wrappers.adapt`).
        allow_model_mismatch: accept a model fitted on another task or plant (the env's
            ``plant_config()``): warn once and force ``adapt_bounds`` on. Default: refuse it with
            a ``ValueError`` naming the differences.
        action_delay: ``"auto"`` (default: identify an actuation delay of 0..3 control steps
            from which lag of the applied actions explains the motion) or an int that fixes it;
            with a delay the QP constrains the predicted state at which its action takes effect
            (:mod:`ssp_gym.wrappers.online`). Actuator gain and lag are identified with it (both
            only with ``adapt_bounds``); ``info["safety"]["identification"]`` reports them.
        obs_noise: the measurement noise of the state (metres, a standard deviation), which
            engages a Kalman observer from the first step; ``None`` (default): the observer
            engages only when noise beyond the model's bounds is detected, its level then
            estimated (:mod:`ssp_gym.wrappers.observer`).
    """

    def __init__(
        self,
        env: gym.Env,
        dynamics: Any = None,
        barriers: Sequence[Barrier] | None = None,
        gamma: float = 10.0,
        *,
        env_zones: bool = True,
        margin: float = 0.001,
        state_fn: StateFn | None = None,
        action_indices: Sequence[int] | None = None,
        e_sdot: Sequence[float] | np.ndarray | None = None,
        e_s: Sequence[float] | np.ndarray | None = None,
        robust: bool = True,
        sampled_data: str = "convex",
        curvature: float = 0.0,
        invalid_action: str = "raise",
        unsafe_start: str = "raise",
        escape_deadlock: bool = True,
        workspace: bool = True,
        solver: str = "auto",
        record_timing: bool = False,
        adapt_bounds: bool = True,
        allow_model_mismatch: bool = False,
        action_delay: int | str = "auto",
        obs_noise: float | None = None,
    ) -> None:
        RecordConstructorArgs.__init__(
            self, dynamics=dynamics if dynamics is None or isinstance(dynamics, str) else None,
            gamma=gamma, env_zones=env_zones, margin=margin, robust=robust,
            sampled_data=sampled_data, curvature=curvature, invalid_action=invalid_action,
            unsafe_start=unsafe_start, escape_deadlock=escape_deadlock, workspace=workspace,
            solver=solver, record_timing=record_timing, adapt_bounds=adapt_bounds,
            allow_model_mismatch=allow_model_mismatch, action_delay=action_delay,
            obs_noise=obs_noise,
        )
        SafetyLayer.__init__(
            self, env, dynamics, gamma=gamma, state_fn=state_fn, action_indices=action_indices,
            e_sdot=e_sdot, e_s=e_s, robust=robust, sampled_data=sampled_data,
            curvature=curvature, invalid_action=invalid_action, unsafe_start=unsafe_start,
            escape_deadlock=escape_deadlock, solver=solver, record_timing=record_timing,
            adapt_bounds=adapt_bounds, allow_model_mismatch=allow_model_mismatch,
            action_delay=action_delay, obs_noise=obs_noise,
        )
        if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a non-negative number of metres, got {margin!r}")
        self.workspace = bool(workspace)
        self.extra_barriers = list(barriers or [])
        self.env_zones = bool(env_zones)
        self.margin = float(margin)
        if not self.extra_barriers and self.contract is None:
            raise ValueError(
                "SafetyFilterWrapper needs something to enforce: this env publishes no zones or "
                "workspace (ssp_gym.safety.SafetyEnv); pass barriers=[...] (e.g. "
                "ssp_gym.safety.Sphere) or use an SSP env"
            )
        self._geometry: Any = None
        self._geometry_read = False

    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        contract = self.contract
        if contract is None:
            return list(self.extra_barriers)
        zones = contract.zone_specs() if self.env_zones else []
        if not self._geometry_read:  # the arm's geometry is constant
            self._geometry = contract.tool_point_geometry()
            self._geometry_read = True
        workspace = None
        if self.workspace and contract.workspace_low is not None:
            workspace = (contract.workspace_low, contract.workspace_high)
        return spatial_barriers(
            zones, geometry=self._geometry,
            offsets=None if self._geometry is not None or not zones
            else contract.tool_point_offsets(),
            workspace=workspace, margin=self.margin, extra=self.extra_barriers,
        )
