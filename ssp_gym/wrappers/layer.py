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
their version, checked tool points, workspace, control period), or for an env with several arms
:class:`ssp_gym.safety.MultiArmSafetyEnv` (one QP over all arms with instrument-to-instrument
rows: :mod:`ssp_gym.wrappers.multi_arm`), nothing else; the model, its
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
one step over-estimates ``b`` by a fraction of the step (docs/performance.md); the guard band
``margin`` (default 1 mm) around env zones covers this and the curvature of the path within a
step, so the tool stays strictly outside the true zone; keep ``margin >= 1 mm`` with cylinders.
For barriers of your own, use ``gamma < 1 / dt`` or inflate them. ``"drift_box"``: the safety
core's rigorous bound over the box the state can drift through in ``dt``
(:mod:`ssp_gym.safety.cbf`), sound without convexity but conservative. ``"none"``: the
continuous-time condition only.

Deadlocks (``escape_deadlock``, on for one arm by default): :mod:`ssp_gym.wrappers.escape`.

Every option is documented once, in :class:`~ssp_gym.wrappers.options.FilterOptions`; the
wrappers take ``options=`` and keyword overrides of it. In a group the leader filters with its
own options except: the model options (``dynamics``, ``state_fn``, ``action_indices``,
``e_sdot``, ``e_s``) come from the first member that sets each, and so do a declared
``action_delay`` and ``obs_noise``; ``robust``, ``adapt_bounds`` and ``allow_model_mismatch``
hold when any member asks for them, ``escape_deadlock`` when any spatial member does; each
member's spatial options shape its own rows. The step itself (checks,
bounds, QP, escape, the check after the step, the info) is the filter core's
(:class:`~ssp_gym.wrappers.core.FilterCore`), shared with the vector filter.

After every step the leader evaluates the spatial barriers at the *measured* state; a negative
value (the tool inside a zone or its guard band) or the env's ``info["collision"]`` sets
``status = "violated"`` for that step (whatever the QP did), counts it in the episode statistics
and warns once per episode: the filter never reports ``"ok"`` while unsafe. ``info["safety"]``
follows :class:`~ssp_gym.wrappers.stats.SafetyInfo`; at the end of an episode
``info["safety_episode"]`` holds :class:`~ssp_gym.wrappers.stats.EpisodeSafetyStats`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.safety import Barrier, SafetyFilter
from ssp_gym.wrappers.adapt import BoundAdapter
from ssp_gym.wrappers.core import FilterCore, build_safety_filter
from ssp_gym.wrappers.core_parts import monitor_state_map
from ssp_gym.wrappers.env_info import env_contract, env_control_dt, registered_env_id
from ssp_gym.wrappers.monitor import UncertaintyMonitorWrapper
from ssp_gym.wrappers.moving_zones import ZoneFollower
from ssp_gym.wrappers.multi_arm import MultiArmRows, multi_arm_contract, multi_arm_plant
from ssp_gym.wrappers.online import OnlineIdentification, make_identification
from ssp_gym.wrappers.options import SAMPLED_DATA_MODES, FilterOptions
from ssp_gym.wrappers.plant import Plant, resolve_plant
from ssp_gym.wrappers.spatial_rows import spatial_barriers
from ssp_gym.wrappers.stats import EpisodeSafetyStats

__all__ = ["SafetyFilterWrapper", "SafetyLayer", "EpisodeSafetyStats",
           "SAMPLED_DATA_MODES", "build_safety_filter"]

#: The options that describe the model (in a group: the first member that sets each).
_MODEL_OPTIONS = ("dynamics", "state_fn", "action_indices", "e_sdot", "e_s")
_OPTION_NAMES = frozenset(FilterOptions.names())


class SafetyLayer(gym.Wrapper):
    """Common machinery of the safety wrappers (see the module docstring). Not used directly.

    The options are readable as attributes (``layer.gamma`` is ``layer.options.gamma``).
    """

    #: Which shipped model this layer's barriers need (``"position"`` or ``"full"``).
    model_kind = "position"
    #: Whether this layer's rows are spatial (its ``escape_deadlock`` counts for the group).
    spatial = True

    def __init__(self, env: gym.Env, options: FilterOptions) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, gym.spaces.Box) or len(env.action_space.shape) != 1:
            raise ValueError(f"the env's action space must be a 1-D Box, got {env.action_space}")
        self.options = options
        self.contract = env_contract(env)
        #: The env's multi-arm contract (``None``: one arm, or no SSP env).
        self.arms = multi_arm_contract(env)
        #: Where the zones and their version are read (either contract).
        self.zone_env: Any = self.contract if self.contract is not None else self.arms
        self.leader: SafetyLayer | None = None
        self.members: list[SafetyLayer] = [self]
        self.monitor: Any = None
        # Claim the safety layers inside: the outermost layer solves for the whole group.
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
        #: The group's filter core (made at the first reset, when the group is known).
        self.core: FilterCore | None = None
        #: Keeps the zone rows on moving zones (the leader's; :mod:`ssp_gym.wrappers.
        #: moving_zones`).
        self.zone_follower = ZoneFollower()
        self._zones_version: int | None = None
        self._act_low = env.action_space.low.astype(np.float64)
        self._act_high = env.action_space.high.astype(np.float64)
        self._act_dtype = env.action_space.dtype

    def __getattr__(self, name: str) -> Any:
        # only reached when normal lookup fails: the options as read-only attributes
        options = self.__dict__.get("options")
        if options is not None and name in _OPTION_NAMES:
            return getattr(options, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------ what a layer contributes
    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        """This layer's own barriers for the current zones (the leader collects them)."""
        raise NotImplementedError

    def rows_changed(self) -> bool:
        """Whether this layer's rows need rebuilding for a reason other than the zones (the
        default: never)."""
        return False

    def observe_rows(self, obs: Any) -> None:
        """Read what this layer's rows follow from an observation (several arms: the yaws)."""

    def prepare_rows(self, action: Any) -> bool:
        """Set this layer's rows for the step ``action`` is about to take; whether they
        changed (the default: they do not depend on it)."""
        return False

    # ------------------------------------------------------------------ group plumbing
    @property
    def is_leader(self) -> bool:
        """Whether this layer solves the QP (it is the outermost safety layer of its group)."""
        return self.leader is None

    @property
    def adapter(self) -> BoundAdapter | None:
        """The group's bound adaptation (``None``: off, or before the first reset)."""
        core = (self.leader or self).core
        return None if core is None else core.systems[0].adapter

    @property
    def tracking(self) -> OnlineIdentification | None:
        """The group's plant identification and observer (``None``: off, or before the first
        reset; :mod:`ssp_gym.wrappers.online`)."""
        core = (self.leader or self).core
        return None if core is None else core.systems[0].tracking

    def group_options(self) -> FilterOptions:
        """The options the group filters with (module docstring)."""
        members = self.members
        changes: dict[str, Any] = {}
        for key in _MODEL_OPTIONS:
            changes[key] = next((getattr(m.options, key) for m in members
                                 if getattr(m.options, key) is not None), None)
        for key in ("robust", "adapt_bounds", "allow_model_mismatch"):
            changes[key] = any(getattr(m.options, key) for m in members)
        escapes = [m.options.escape_deadlock for m in members if m.spatial]
        changes["escape_deadlock"] = (True if True in escapes else "auto" if "auto" in escapes
                                      else False)
        changes["action_delay"] = next((m.options.action_delay for m in members
                                        if m.options.action_delay != "auto"), "auto")
        changes["obs_noise"] = next((m.options.obs_noise for m in members
                                     if m.options.obs_noise is not None), None)
        return dataclasses.replace(self.options, **changes)

    def _make_core(self) -> FilterCore:
        """The group's plant (the first explicit model option over the members; with no model
        given, the shipped model the members' barriers need) and its filter core."""
        options = self.group_options()
        kinds = {m.model_kind for m in self.members}
        if self.arms is not None and kinds != {"position"}:
            raise ValueError(
                f"{type(self.arms).__name__} has {self.arms.n_arms} arms: the behavioural tube "
                "(TaskSpaceWrapper) measures one tool pose, so a safety group on it takes "
                "spatial layers only (SafetyFilterWrapper)")
        if self.arms is not None and options.dynamics is None:
            if options.state_fn is not None or options.action_indices is not None:
                raise ValueError("state_fn / action_indices go with dynamics=<your model>; the "
                                 "shipped arm models read every arm's tip themselves")
            self.plant = multi_arm_plant(self.arms, e_sdot=options.e_sdot, e_s=options.e_s)
            return self._core_for(self.plant, options, None)
        self.plant = plant = resolve_plant(
            env_id=registered_env_id(self.env),
            observation_space=self.env.observation_space,
            action_space=self.env.action_space,
            control_dt=env_control_dt(self.env),
            kind="joint" if len(kinds) > 1 else next(iter(kinds)),
            env_plant=self.contract.plant_config() if self.contract is not None else None,
            allow_model_mismatch=options.allow_model_mismatch,
            **{key: getattr(options, key) for key in _MODEL_OPTIONS},
        )
        contract = self.contract
        workspace = None
        if contract is not None and contract.workspace_low is not None:
            workspace = (contract.workspace_low, contract.workspace_high)
        return self._core_for(plant, options, workspace)

    def _core_for(self, plant: Plant, options: FilterOptions,
                  workspace: tuple[np.ndarray, np.ndarray] | None) -> FilterCore:
        """The filter core over ``plant`` (``workspace``: where the env clips the tip, for the
        identification's state box)."""
        source = state_map = None
        monitor = self.monitor
        if monitor is not None:
            state_map = monitor_state_map(plant.model, *monitor.monitored_state())
            source = lambda: (monitor.filter_bounds(),)  # noqa: E731
        adapt = (options.adapt_bounds or bool(plant.mismatch)) and options.robust
        idx = plant.action_indices
        tracking = make_identification(plant, self._act_low[idx], self._act_high[idx],
                                       options.action_delay, options.obs_noise, adapt, workspace)
        return FilterCore(plant, options, self._act_low, self._act_high, monitor=source,
                          monitor_map=state_map, tracking=[tracking], owner="this env")

    def _refresh(self) -> None:
        """Every member's barriers for the env's current zones, to the core."""
        if self.zone_env is not None:
            self._zones_version = self.zone_env.zones_version
        self.core.set_barriers({0: self._barriers()})
        self._follow_zones()

    def _follow_zones(self) -> None:
        """The new filter's moving zones: velocities and estimates for its rows."""
        if self.zone_env is not None:
            self.zone_follower.bind(self.core.filter, self.zone_env, self.plant.dt)

    def _barriers(self) -> list[Barrier]:
        out: list[Barrier] = []
        for member in self.members:
            out.extend(member.layer_barriers(self.plant))
        return out

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if not self.is_leader:
            return obs, info
        if self.core is None:
            self.core = self._make_core()
        if self.zone_env is not None:
            self._zones_version = self.zone_env.zones_version
        self.zone_follower.reset()
        if self.arms is not None:
            for m in self.members:
                m.observe_rows(obs)
        warned = self.core.reset(self.plant.state(obs), {0: self._barriers()})
        self._follow_zones()
        if warned:
            info["safety_warning"] = warned[0]
        return obs, info

    def step(self, action: Any):
        if not self.is_leader:
            return self.env.step(action)
        core = self.core
        if core is None or core.filter is None:
            raise RuntimeError("call reset() before step()")
        contract = self.zone_env
        if contract is not None and contract.zones_version != self._zones_version:
            self._refresh()  # the zones changed since the filter was built
        if self.arms is not None and any([m.prepare_rows(action) for m in self.members]):
            core.filter.point_evaluator.key = None  # the rows changed with the action's yaw
        applied, safety = core.certify(action)
        obs, reward, terminated, truncated, info = self.env.step(applied.astype(self._act_dtype))
        if self.arms is not None:
            for m in self.members:
                m.observe_rows(obs)
        follower = self.zone_follower
        follower.tick()
        if (contract is not None and contract.zones_version != self._zones_version) or (
                self.arms is not None and any(m.rows_changed() for m in self.members)):
            # zones that changed during the step (a wrapper inside calling set_nogo), or a
            # handover's exemption: the check below and the next QP both see the current ones
            self._refresh()
        elif follower.live:  # moving zones: their rows to where they are now
            follower.update(core.filter, contract)
        try:
            s, error = self.plant.state(obs), None
        except ValueError as exc:  # a measured state the filter cannot read
            s, error = None, str(exc)
        core.observe(s, info.get("collision", False), error=error)
        info["safety"] = safety
        if terminated or truncated:
            info["safety_episode"] = core.episode_stats()
        return obs, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """The wrapped goal env's vectorised ``compute_reward`` (so HER works on the stack)."""
        return self.env.get_wrapper_attr("compute_reward")(achieved_goal, desired_goal, info)

    # ------------------------------------------------------------------ introspection
    @property
    def safety_filter(self) -> SafetyFilter:
        """The group's current :class:`~ssp_gym.safety.SafetyFilter` (after ``reset``)."""
        core = (self.leader or self).core
        if core is None or core.filter is None:
            raise RuntimeError("call reset() first: the filter is built per episode")
        return core.filter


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
        options: a :class:`~ssp_gym.wrappers.options.FilterOptions` (default: its defaults).
        **overrides: any :class:`~ssp_gym.wrappers.options.FilterOptions` field, applied on top
            of ``options`` (``gamma=8.0``, ``margin=0.002``, ``dynamics=model``, ...). An unknown
            keyword raises ``TypeError`` naming the closest option; a wrong value fails here.
    """

    def __init__(self, env: gym.Env, options: FilterOptions | None = None,
                 **overrides: Any) -> None:
        opts = FilterOptions.build(options, overrides, owner="SafetyFilterWrapper")
        RecordConstructorArgs.__init__(self, **opts.recorded())
        SafetyLayer.__init__(self, env, opts)
        if not opts.barriers and self.contract is None and self.arms is None:
            raise ValueError(
                "SafetyFilterWrapper needs something to enforce: this env publishes no zones or "
                "workspace (ssp_gym.safety.SafetyEnv); pass barriers=[...] (e.g. "
                "ssp_gym.safety.Sphere) or use an SSP env"
            )
        self._geometry: Any = None
        self._geometry_read = False
        #: The rows over every arm (a multi-arm env; :mod:`ssp_gym.wrappers.multi_arm`).
        self.arm_rows = None if self.arms is None else MultiArmRows(
            self.arms, opts.margin, zones=opts.env_zones, workspace=opts.workspace)

    def rows_changed(self) -> bool:
        """Whether a handover's exemption of instrument pairs changed (several arms)."""
        return self.arm_rows is not None and self.arm_rows.changed()

    def observe_rows(self, obs: Any) -> None:
        """The measured yaws the instrument rows follow (several arms)."""
        if self.arm_rows is not None:
            self.arm_rows.observe(obs)

    def prepare_rows(self, action: Any) -> bool:
        """The yaw intervals of the coming step (several arms; the yaw passes the filter)."""
        if self.arm_rows is None:
            return False
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != self._act_low.shape:
            return False  # the core refuses it (or brakes) with the precise error
        return self.arm_rows.prepare(a)

    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        contract = self.contract
        opts = self.options
        if self.arm_rows is not None:
            return self.arm_rows.barriers(list(opts.barriers))
        if contract is None:
            return list(opts.barriers)
        zones = contract.zone_specs() if opts.env_zones else []
        if not self._geometry_read:  # the arm's geometry is constant
            self._geometry = contract.tool_point_geometry()
            self._geometry_read = True
        workspace = None
        if opts.workspace and contract.workspace_low is not None:
            workspace = (contract.workspace_low, contract.workspace_high)
        return spatial_barriers(
            zones, geometry=self._geometry,
            offsets=None if self._geometry is not None or not zones
            else contract.tool_point_offsets(),
            workspace=workspace, margin=opts.margin, extra=opts.barriers,
        )
