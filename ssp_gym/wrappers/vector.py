"""The safety filter over a Gymnasium vector env: every sub-env in one batched QP call per step.

Two ways to filter a vector env:

* **per sub-env**: put :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (or a whole stack) inside
  ``gym.make_vec``, in either vectorisation mode::

      gym.make_vec("SSP/NeedleReach-v0", num_envs=4, vectorization_mode="async",
                   wrappers=[SafetyFilterWrapper], nogo="sphere")

  (or make the registered safe variant ``"SSP/SafeNeedleReach-v0"``, see
  :mod:`ssp_gym.wrappers.registration`). Each sub-env solves its own QP; ``async`` runs them
  in parallel processes.
* **batched**: :class:`VectorSafetyFilter` wraps the vector env of *unfiltered* sub-envs and
  filters all actions with one :class:`~ssp_gym.safety.BatchSafetyFilter` call per step (one
  vectorised row build, the vectorised exact closed form, proxsuite only for the rare systems
  with two or more active rows). Everything around the QP is the per-env wrapper's, per
  sub-env: the same :class:`~ssp_gym.wrappers.core.FilterCore` runs both, so each sub-env has
  its own bound adaptation, deadlock escape, "violated" check and episode statistics, and the
  actions equal the per-sub-env wrapper's (tested to 1e-6, with the adaptation, the escape and
  the behavioural rows on).

This class is the shell: it reads each sub-env's contract (:class:`ssp_gym.safety.SafetyEnv`,
with ``vec_env.get_attr`` / ``vec_env.call``), builds each sub-env's barriers with the
functions the per-env wrapper uses (:func:`~ssp_gym.wrappers.plant.resolve_plant`,
:func:`~ssp_gym.wrappers.spatial_rows.spatial_barriers`), follows the autoreset mode, and hands the
rest to the core. Barriers are held per system by :class:`~ssp_gym.safety.PerSystemBarrier`
(row ``i`` of a batch evaluated with sub-env ``i``'s barrier); sub-envs with fewer rows than
the others get always-satisfied padding rows. Before every step (and after it, for zones
changed during it) the sub-envs' ``zones_version`` are read, and the barriers of a sub-env
whose zones changed (a reset, ``set_nogo``) are replaced; zones that move by themselves, or
through ``set_nogo`` without a velocity, are followed every step
(:mod:`ssp_gym.wrappers.moving_zones`, per sub-env). Each sub-env has its own plant
identification (``action_delay``, ``obs_noise``: :mod:`ssp_gym.wrappers.online`), as its
per-env wrapper would.

What the per-env stack gets from other wrappers, the vector filter gets so:

* **the behavioural (task-space) rows**: ``task_space=`` (a
  :class:`~ssp_gym.wrappers.task_spec.TaskSpec`, a dict of its fields, or ``True`` for the
  defaults) adds the row :class:`~ssp_gym.wrappers.TaskSpaceWrapper` would (in the task frame
  by default: each sub-env's tube follows the anchor and phase of its own observation, read
  with an in-process sub-env's ``behaviour_frame``; the demonstrations are shared), and filters
  with the joint model (as ``SafetyFilterWrapper(TaskSpaceWrapper(env))``: one joint QP, the
  behavioural rows relaxed first), with the same two rows that keep that model off the
  sub-envs' yaw clip (:meth:`TaskSpec.domain <ssp_gym.wrappers.task_spec.TaskSpec.domain>`;
  ``domain_rows=False`` in ``task_space`` turns them off);
* **the monitor's grown bounds**: put an :class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper`
  inside each sub-env (``gym.make_vec(..., wrappers=[UncertaintyMonitorWrapper])``); the filter
  reads every sub-env's ``filter_bounds()`` through ``call`` before each QP (each sub-env's own,
  as its per-env wrapper would). The monitor sees the applied action (the vector env passes it).

``zones_version`` is read every step: in a ``SyncVectorEnv`` the filter keeps, per sub-env, the
object ``get_attr`` finds the attribute on and reads it there (the same value, without walking
the wrapper chain of every sub-env every step); in other vector envs, e.g. the worker processes
of ``AsyncVectorEnv``, it asks ``get_attr``.

Autoreset modes (``gymnasium.vector.AutoresetMode``):

* ``NEXT_STEP`` (the default of ``SyncVectorEnv``/``AsyncVectorEnv``): after a sub-env's
  episode ends, its action in the next step is ignored by the vector env (it is reset instead);
  the filter reports that step as ``status == "autoreset"`` for that sub-env (nothing was
  applied) and rebuilds its barriers from the new episode.
* ``SAME_STEP``: the sub-env is reset inside the step that ended its episode; the filter checks
  the episode's last state (``info["final_obs"]``; not where its zones moved: their last
  positions went with the reset) and collision (``info["final_info"]``) and rebuilds its
  barriers right after that step (the returned observation is the new episode's).
* ``DISABLED``: reset sub-envs yourself with ``reset(options={"reset_mask": mask})``; the
  filter rebuilds the barriers of the masked sub-envs.

>>> import gymnasium as gym, numpy as np, ssp_gym
>>> from ssp_gym.wrappers.vector import VectorSafetyFilter
>>> envs = VectorSafetyFilter(gym.make_vec("SSP/NeedleReach-v0", num_envs=2,
...                                        vectorization_mode="sync", nogo="sphere"))
>>> obs, info = envs.reset(seed=0)
>>> obs, reward, terminated, truncated, info = envs.step(np.zeros((2, 5)))
>>> info["safety"]["action"].shape, info["safety"]["status"].tolist()
((2, 5), ['ok', 'ok'])
>>> envs.close()

"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv, VectorWrapper
from gymnasium.vector.utils import iterate

from ssp_gym.safety import (
    Barrier,
    BatchSafetyFilter,
    BehaviourFrameEnv,
    TaskFrameBarrier,
    zone_motion_of,
)
from ssp_gym.validation import check_choice
from ssp_gym.wrappers.adapt import BoundAdapter
from ssp_gym.wrappers.core import FilterCore
from ssp_gym.wrappers.core_parts import monitor_state_map
from ssp_gym.wrappers.moving_zones import BatchZoneFollower
from ssp_gym.wrappers.online import make_identification
from ssp_gym.wrappers.options import FilterOptions
from ssp_gym.wrappers.plant import resolve_plant
from ssp_gym.wrappers.spatial_rows import spatial_barriers
from ssp_gym.wrappers.stats import stack_episodes
from ssp_gym.wrappers.task_spec import TaskSpec, check_frame_source

__all__ = ["VectorSafetyFilter", "BACKENDS"]

#: The batched solver backends (:class:`~ssp_gym.safety.BatchSafetyFilter`).
BACKENDS = ("closed_form", "proxsuite_parallel")
#: The names of :class:`ssp_gym.safety.SafetyEnv` a sub-env must have for its zones to be used.
_CONTRACT = ("zones_version", "zone_specs", "tool_point_offsets", "tool_point_geometry",
             "workspace_low", "workspace_high", "control_dt")
_OPTION_NAMES = frozenset(FilterOptions.names())
_MODEL_OPTIONS = ("dynamics", "state_fn", "action_indices", "e_sdot", "e_s")


class _Specs:
    """A sub-env's zone specs where :func:`~ssp_gym.safety.zone_motion_of` wants an env."""

    def __init__(self, specs: list[dict[str, Any]]) -> None:
        self.specs = specs

    def zone_specs(self) -> list[dict[str, Any]]:
        return self.specs


def _attr_owner(env: gym.Env, name: str) -> Any:
    """The wrapper (or the base env) that ``env.get_wrapper_attr(name)`` reads ``name`` from:
    the outermost one that has it."""
    while not hasattr(env, name):
        env = env.env  # an env without it anywhere raises AttributeError, as get_wrapper_attr
    return env


class VectorSafetyFilter(VectorWrapper):
    """Filter the actions of every sub-env with one batched robust CBF-QP call per step.

    The filter of :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (by default: the sub-envs' own
    no-go zones and walls, the shipped position-only model and its bounds, the jaw passed
    through, the deadlock escape and the bound adaptation per sub-env), for all sub-envs at
    once. See the module docstring for how barriers follow each sub-env, the behavioural rows,
    the monitor and the autoreset modes.

    ``info["safety"]`` holds the keys of :class:`~ssp_gym.wrappers.stats.SafetyInfo` as arrays
    over the sub-envs (``nan`` on padding rows of ``barrier_values``), with the ``_safety`` mask
    of vector infos; ``status`` may also be ``"autoreset"`` where the vector env ignored the
    action to reset that sub-env. When a sub-env's episode ends, ``info["safety_episode"]``
    holds its statistics (:class:`~ssp_gym.wrappers.EpisodeSafetyStats` keys), masked by
    ``info["_safety_episode"]``.

    Args:
        env: a vector env of *unfiltered* sub-envs (e.g. from ``gym.make_vec``).
        options: a :class:`~ssp_gym.wrappers.options.FilterOptions`, for every sub-env; a
            ``state_fn`` reads one sub-env's observation (without one, the model's selection
            reads the whole batch at once).
        backend: the :class:`~ssp_gym.safety.BatchSafetyFilter` backend (:data:`BACKENDS`).
        task_space: the behavioural row (module docstring; ``None``: none).
        **overrides: :class:`~ssp_gym.wrappers.options.FilterOptions` fields on top of
            ``options``.
    """

    def __init__(self, env: VectorEnv, options: FilterOptions | None = None, *,
                 backend: str = "closed_form",
                 task_space: TaskSpec | dict[str, Any] | bool | None = None,
                 **overrides: Any) -> None:
        opts = FilterOptions.build(options, overrides, owner="VectorSafetyFilter",
                                   extra=("backend", "task_space"))
        super().__init__(env)
        self.options = opts
        self.backend = check_choice("backend", backend, BACKENDS)
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"the sub-envs' action space must be a 1-D Box, got {space}")
        self.task = None if task_space is None or task_space is False else TaskSpec.of(
            task_space)
        self.autoreset_mode = AutoresetMode(
            env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        )
        n = self.num_envs
        self._low = space.low.astype(np.float64)
        self._high = space.high.astype(np.float64)
        if self._has("arm_workspace") and self._has("instrument_exempt"):
            raise ValueError(
                "VectorSafetyFilter covers one-arm sub-envs; these have several arms "
                "(ssp_gym.safety.MultiArmSafetyEnv). Filter each sub-env instead: "
                "gym.make_vec(env_id, num_envs, wrappers=[SafetyFilterWrapper]) (the filter over "
                "both arms, ssp_gym.wrappers.multi_arm)")
        #: Whether the sub-envs implement :class:`ssp_gym.safety.SafetyEnv`.
        self.has_contract = all(self._has(name) for name in _CONTRACT)
        spatial = bool(opts.barriers) or (self.has_contract and (opts.env_zones
                                                                 or opts.workspace))
        if not spatial and self.task is None:
            raise ValueError(
                "VectorSafetyFilter needs something to enforce: the sub-envs publish no zones or "
                "workspace (ssp_gym.safety.SafetyEnv); pass barriers=[...] or task_space=..."
            )
        spec = env.get_attr("spec")[0]
        self._env_id = getattr(spec, "id", None)
        dt = float(env.get_attr("control_dt")[0]) if self._has("control_dt") else None
        plants = env.call("plant_config") if self._has("plant_config") else [None]
        if any(p != plants[0] for p in plants):
            raise ValueError("the sub-envs have different plant_config(): one model cannot fit "
                             f"them all ({plants})")
        kind = "position" if self.task is None else ("joint" if spatial else "full")
        self.plant = resolve_plant(
            env_id=self._env_id, observation_space=env.single_observation_space,
            action_space=space, control_dt=dt, kind=kind, env_plant=plants[0],
            allow_model_mismatch=opts.allow_model_mismatch,
            **{key: getattr(opts, key) for key in _MODEL_OPTIONS},
        )
        self.model = self.plant.model
        self.action_indices = self.plant.action_indices
        #: Each sub-env's behavioural barrier (``frame="task"``: its own frame per sub-env,
        #: the demonstrations shared), and where its anchor entries come from.
        self._task_barriers: list[Barrier] = []
        #: The rows that keep the behavioural row's full-pose model off the yaw clip (shared).
        self._domain_rows: list[Barrier] = []
        self._frame_source: BehaviourFrameEnv | None = None
        self._anchor_entries: np.ndarray | None = None
        if self.task is not None:
            self._frame_source = self._behaviour_frames() if self.task.frame == "task" else None
            barrier, self._anchor_entries = self.task.build(self.plant, self._env_id,
                                                            self._frame_source)
            framed = isinstance(barrier, TaskFrameBarrier)
            self._task_barriers = [copy.copy(barrier) if framed and i else barrier
                                   for i in range(n)]
            # the full-pose model's domain, as TaskSpaceWrapper's (off the sub-envs' yaw clip)
            clip = None
            if self._has("yaw_limit") and self._has("max_yaw_step"):
                clip = TaskSpec.yaw_clip_of(list(zip(env.get_attr("yaw_limit"),
                                                     env.get_attr("max_yaw_step"))))
            self._domain_rows = self.task.domain(clip, self.plant)
        source = state_map = None
        if self._has("filter_bounds"):  # an UncertaintyMonitorWrapper in every sub-env
            monitored = env.call("monitored_state")
            if any(m != monitored[0] for m in monitored):
                raise ValueError(f"the sub-envs' monitors read different states ({monitored})")
            state_map = monitor_state_map(self.model, *monitored[0])
            source = self._monitored_bounds
        self._geometry: list[Any] | None = None
        #: each sub-env's workspace box (``None``: none), and the walls the rows keep
        boxes: list[tuple[np.ndarray, np.ndarray] | None] = [None] * n
        if self.has_contract:
            # constant per sub-env (the arm's geometry and the workspace): read once
            self._geometry = list(env.call("tool_point_geometry"))
            lows, highs = env.get_attr("workspace_low"), env.get_attr("workspace_high")
            boxes = [None if lo is None else (np.asarray(lo), np.asarray(hi))
                     for lo, hi in zip(lows, highs)]
        self._workspace = boxes if opts.workspace else [None] * n
        idx = self.plant.action_indices
        adapt = (opts.adapt_bounds or bool(self.plant.mismatch)) and opts.robust
        tracking = [make_identification(self.plant, self._low[idx], self._high[idx],
                                        opts.action_delay, opts.obs_noise, adapt, boxes[i])
                    for i in range(n)]
        self.core = FilterCore(self.plant, opts, self._low, self._high, n, backend=backend,
                               monitor=source, monitor_map=state_map, tracking=tracking,
                               owner="these envs")
        #: Keeps every sub-env's zone rows on its moving zones (ssp_gym.wrappers.moving_zones).
        self.zone_follower = BatchZoneFollower(n)
        self._zone_specs: list[list[dict[str, Any]]] = [[] for _ in range(n)]
        self._has_zone_motion = self.has_contract and self._has("zone_motion")
        self._versions = np.full(n, -1)
        #: Per in-process sub-env, the object its ``zones_version`` lives on (``None``: ask
        #: ``get_attr`` every step).
        self._version_owners: list[Any] | None = None
        base = env.unwrapped
        if self.has_contract and isinstance(base, SyncVectorEnv):
            self._version_owners = [_attr_owner(sub, "zones_version") for sub in base.envs]
        self._obs: Any = None
        self._started = False
        self._pending = np.zeros(n, dtype=bool)  # NEXT_STEP: reset instead of stepped next

    def __getattr__(self, name: str) -> Any:
        # only reached when normal lookup fails: the options as read-only attributes
        options = self.__dict__.get("options")
        if options is not None and name in _OPTION_NAMES:
            return getattr(options, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------ sub-env attributes
    def _has(self, name: str) -> bool:
        """Whether every sub-env (or a wrapper of it) has ``name``. Asked, never tried: an
        exception in an ``AsyncVectorEnv`` worker ends that worker."""
        return all(self.env.call("has_wrapper_attr", name))

    def _monitored_bounds(self) -> tuple[tuple[np.ndarray | None, np.ndarray | None], ...]:
        return self.env.call("filter_bounds")

    def _zone_versions(self) -> np.ndarray:
        """Every sub-env's current ``zones_version`` (module docstring: read where it lives in
        a ``SyncVectorEnv``, through ``get_attr`` otherwise)."""
        owners = self._version_owners
        if owners is None:
            return np.asarray(self.env.get_attr("zones_version"))
        return np.array([o.zones_version for o in owners])

    def _single_obs(self, obs: Any) -> list[Any]:
        return list(iterate(self.env.observation_space, obs))

    @property
    def adapters(self) -> list[BoundAdapter | None]:
        """Each sub-env's bound adaptation (``None``: off)."""
        return [sys.adapter for sys in self.core.systems]

    # ------------------------------------------------------------------ barriers per episode
    def _sub_env_barriers(self, which: np.ndarray) -> dict[int, list[Barrier]]:
        """The barriers of the sub-envs in ``which`` for their current zones."""
        idx = np.flatnonzero(which)
        opts = self.options
        task = self._task_barriers
        domain = self._domain_rows
        if not self.has_contract:
            return {int(i): list(opts.barriers) + task[i:i + 1] + domain for i in idx}
        specs = self.env.call("zone_specs") if opts.env_zones else [[]] * self.num_envs
        offsets = None
        if self._geometry is None or any(g is None for g in self._geometry):
            offsets = self.env.call("tool_point_offsets")
        out: dict[int, list[Barrier]] = {}
        for i in idx:
            self._zone_specs[i] = list(specs[i])
            geometry = self._geometry[i]
            out[int(i)] = spatial_barriers(
                specs[i], geometry=geometry,
                offsets=None if geometry is not None else np.asarray(offsets[i]),
                workspace=self._workspace[i], margin=opts.margin, extra=opts.barriers,
            ) + task[i:i + 1] + domain
        return out

    def _refresh(self, which: np.ndarray, versions: np.ndarray | None = None) -> None:
        """Give the core the barriers of the sub-envs in ``which`` for their current zones."""
        if not np.any(which):
            return
        if versions is None and self.has_contract:
            versions = self._zone_versions()
        if versions is not None:
            self._versions[which] = versions[which]
        self.core.set_barriers(self._sub_env_barriers(which))
        self._follow_zones(which)

    def _follow_zones(self, which: np.ndarray) -> None:
        """The rebuilt rows of the sub-envs in ``which``: their moving zones' velocities and
        estimates (every sub-env's moving rows then into the batched problem)."""
        if not self.has_contract:
            return
        rows = [self.core.system_barriers(i) for i in range(self.num_envs)]
        self.zone_follower.bind(which, rows, self._zone_specs, self._zone_motion, self.plant.dt)
        self.zone_follower.apply(self.core.batch.single)

    def _zone_motion(self, i: int | None = None) -> Any:
        """Sub-env ``i``'s ``zone_motion_of`` arrays (every sub-env's, as a list, for
        ``i=None``); from its zone specs when the sub-envs have no ``zone_motion``."""
        if self._has_zone_motion:
            every = self.env.call("zone_motion")
        else:
            every = [zone_motion_of(_Specs(sp)) for sp in self.env.call("zone_specs")]
        return list(every) if i is None else every[i]

    def _start_episodes(self, which: np.ndarray, states: np.ndarray) -> None:
        """New episodes in ``which`` at ``states``: barriers, statistics, the unsafe start."""
        if not np.any(which):
            return
        if self.has_contract:
            self._versions[which] = self._zone_versions()[which]
        self.zone_follower.reset(which)
        self.core.reset(states, self._sub_env_barriers(which), which)
        self._follow_zones(which)

    def _behaviour_frames(self) -> BehaviourFrameEnv:
        """A sub-env whose ``behaviour_frame(obs)`` reads the task frames of the batch (a
        function of the observation alone, so one in-process sub-env reads every sub-env's)."""
        envs = getattr(self.env.unwrapped, "envs", None)
        if not envs:
            raise ValueError(
                "task_space with frame='task' reads each sub-env's anchor and phase with "
                "behaviour_frame(obs) of an in-process sub-env (gymnasium.vector.SyncVectorEnv, "
                "vectorization_mode='sync'); these sub-envs run in other processes: use "
                "task_space={'frame': 'absolute', ...} or a synchronous vector env")
        return check_frame_source(envs[0].unwrapped)

    def _read_frames(self, obs: Any) -> None:
        """Every sub-env's tube to the anchor and phase its observation shows (``frame="task"``:
        :meth:`TaskSpaceWrapper.observe <ssp_gym.wrappers.TaskSpaceWrapper.observe>` per
        sub-env)."""
        source = self._frame_source
        if source is None:
            return
        anchors, phases = source.behaviour_frame(obs)
        anchors = np.asarray(anchors, dtype=np.float64)[:, self._anchor_entries]
        for barrier, anchor, phase in zip(self._task_barriers, anchors, np.asarray(phases)):
            barrier.set_frame(anchor, int(phase))

    def _states(self, obs: Any) -> np.ndarray:
        plant = self.plant
        if plant.batch_state:
            s = np.asarray(plant.state_fn(obs), dtype=np.float64)
        else:
            s = np.stack([np.asarray(plant.state_fn(o), dtype=np.float64)
                          for o in self._single_obs(obs)])
        if s.shape != (self.num_envs, plant.n_state):
            raise ValueError(
                f"the states have shape {s.shape}; expected ({self.num_envs}, {plant.n_state})"
            )
        return s

    @property
    def safety_filter(self) -> BatchSafetyFilter:
        """The current :class:`~ssp_gym.safety.BatchSafetyFilter` (after ``reset``)."""
        if self.core.batch is None:
            raise RuntimeError("call reset() first: the filter is built per episode")
        return self.core.batch

    # ------------------------------------------------------------------ vector env API
    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call a method of every sub-env (forwarded to the wrapped vector env)."""
        return self.env.call(name, *args, **kwargs)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """An attribute of every sub-env (forwarded to the wrapped vector env)."""
        return self.env.get_attr(name)

    def set_attr(self, name: str, values: Any) -> None:
        """Set an attribute of every sub-env (forwarded to the wrapped vector env)."""
        self.env.set_attr(name, values)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        # read the mask first: the vector env pops it from the options
        mask = None if options is None else options.get("reset_mask")
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        which = np.ones(self.num_envs, dtype=bool) if mask is None else np.array(mask, bool)
        if not self._started and not which.all():
            raise RuntimeError("the first reset must reset every sub-env (no reset_mask)")
        self._pending[which] = False
        self._read_frames(obs)
        self._start_episodes(which, self._states(obs))
        self._started = True
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        n = self.num_envs
        skipped = self._pending.copy()
        if self.has_contract:  # zones changed since the rows were built (set_nogo)
            versions = self._zone_versions()
            changed = (versions != self._versions) & ~skipped
            if np.any(changed):
                self._refresh(changed, versions)
        applied, safety = self.core.certify(actions, skip=skipped)

        obs, reward, terminated, truncated, info = self.env.step(
            applied.astype(self.single_action_space.dtype))
        self._obs = obs
        done = np.logical_or(terminated, truncated)
        # a sub-env reset inside this step (SAME_STEP) shows the new episode: this step's last
        # state and collision are in final_obs / final_info
        fresh = done if self.autoreset_mode == AutoresetMode.SAME_STEP else np.zeros(n, bool)
        kept = ~skipped & ~fresh  # (the sub-envs reset in this step: _start_episodes below)
        self._read_frames(obs)
        follower = self.zone_follower
        follower.tick(kept)
        if self.has_contract:  # zones changed during the step (a wrapper inside: set_nogo)
            versions = self._zone_versions()
            changed = (versions != self._versions) & kept
            if np.any(changed):
                self._refresh(changed, versions)
                kept = kept & ~changed
            if follower.live:  # moving zones: their rows to where they are now
                follower.update(self.core.batch.single,
                                self._zone_motion() if follower.declares else None, kept)
        states = self._states(obs)
        collision = np.array(info.get("collision", np.zeros(n, dtype=bool)), dtype=bool)
        last, unknown = states, np.zeros(n, dtype=bool)
        if np.any(fresh):
            last, unknown = self._final_states(states, collision, fresh, info)
        self.core.observe(last, collision, skip=skipped, unknown=unknown)
        info["safety"] = safety
        info["_safety"] = np.ones(n, dtype=bool)
        ended = done & ~skipped
        if np.any(ended):
            info["safety_episode"], info["_safety_episode"] = stack_episodes(
                {int(i): self.core.episode_stats(int(i)) for i in np.flatnonzero(ended)}, n)

        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            # the sub-envs reset in this step (their action was ignored) start a new episode
            self._start_episodes(skipped, states)
            self._pending = done & ~skipped
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            self._start_episodes(done, states)
        return obs, reward, terminated, truncated, info

    def _final_states(self, states: np.ndarray, collision: np.ndarray, fresh: np.ndarray,
                      info: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The states (and, in ``collision``, the collisions) of the last step of the episodes
        that ended and were reset within this step, from ``final_obs`` / ``final_info``;
        ``unknown`` where the vector env did not give them or the zones moved."""
        last = states.copy()
        unknown = np.zeros(self.num_envs, dtype=bool)
        final_obs = info.get("final_obs")
        final_info = info.get("final_info", {})
        has_obs = info.get("_final_obs", np.zeros(self.num_envs, bool))
        for i in np.flatnonzero(fresh):
            hit = final_info.get("collision")
            collision[i] = bool(hit[i]) if hit is not None else False
            # where the episode's zones moved, where they were at its last step is gone with
            # the reset: its last state cannot be checked against them (the env's collision
            # still counts)
            if final_obs is None or not has_obs[i] or self.zone_follower.followers[i].live:
                unknown[i] = True
                continue
            last[i] = self.plant.state(final_obs[i])
        return last, unknown
