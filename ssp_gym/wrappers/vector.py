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
  with two or more active rows). Its actions equal the per-sub-env wrapper's (tested to 1e-6).

The batched problem is built from each sub-env's contract (:class:`ssp_gym.safety.SafetyEnv`,
read with ``vec_env.get_attr`` / ``vec_env.call``) by the same functions the per-env wrapper
uses (:func:`~ssp_gym.wrappers.plant.resolve_plant`, :func:`~ssp_gym.wrappers.zones.
spatial_barriers`, :func:`~ssp_gym.wrappers.layer.build_safety_filter`). Barriers are held per
system by :class:`~ssp_gym.safety.PerSystemBarrier` (row ``i`` of a batch evaluated with
sub-env ``i``'s barrier), so one :class:`~ssp_gym.safety.SafetyFilter` configuration serves the
whole batch; sub-envs with fewer rows than the others get always-satisfied padding rows. Before
every step the sub-envs' ``zones_version`` are read, and the barriers of a sub-env whose zones
changed (a reset, ``set_nogo``) are rebuilt; zones that move by themselves, or through
``set_nogo`` without a velocity, are followed every step (:mod:`ssp_gym.wrappers.moving_zones`,
per sub-env). (In a ``SyncVectorEnv`` the filter keeps, per
sub-env, the object ``get_attr`` finds the attribute on and reads it there: the same value,
without walking the wrapper chain of every sub-env every step; in other vector envs, e.g. the
worker processes of ``AsyncVectorEnv``, it asks ``get_attr``.)

Autoreset modes (``gymnasium.vector.AutoresetMode``):

* ``NEXT_STEP`` (the default of ``SyncVectorEnv``/``AsyncVectorEnv``): after a sub-env's
  episode ends, its action in the next step is ignored by the vector env (it is reset instead);
  the filter reports that step as ``status == "autoreset"`` for that sub-env (nothing was
  applied) and rebuilds its barriers from the new episode.
* ``SAME_STEP``: the sub-env is reset inside the step that ended its episode; the filter
  rebuilds its barriers right after that step (the returned observation is the new episode's).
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

Not done by the batched filter (use the per-sub-env stack inside ``make_vec`` for these): the
step-time heuristics of :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (an
:class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper` feeding grown bounds; the deadlock escape,
refused here: compare with per-sub-env wrappers made with ``escape_deadlock=False``), and the
behavioural (task-space) barrier.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv, VectorWrapper
from gymnasium.vector.utils import iterate

from ssp_gym.safety import (
    Barrier,
    BatchSafetyFilter,
    InactiveBarrier,
    PerSystemBarrier,
    zone_motion_of,
)
from ssp_gym.wrappers.adapt import BoundAdapter
from ssp_gym.wrappers.layer import (
    CHANGE_TOL,
    ON_BAD_INPUT,
    SAMPLED_DATA_MODES,
    build_safety_filter,
)
from ssp_gym.wrappers.moving_zones import BatchZoneFollower
from ssp_gym.wrappers.plant import StateFn, resolve_plant
from ssp_gym.wrappers.stats import EpisodeSafetyStats
from ssp_gym.wrappers.zones import spatial_barriers

__all__ = ["VectorSafetyFilter"]

#: The names of :class:`ssp_gym.safety.SafetyEnv` a sub-env must have for its zones to be used.
_CONTRACT = ("zones_version", "zone_specs", "tool_point_offsets", "tool_point_geometry",
             "workspace_low", "workspace_high", "control_dt")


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

    The QP of :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (by default: the sub-envs' own
    no-go zones and walls, the shipped position-only model and its bounds, the jaw passed
    through), solved for all sub-envs at once by :class:`~ssp_gym.safety.BatchSafetyFilter`.
    See the module docstring for how barriers follow each sub-env and for the autoreset modes.

    ``info["safety"]`` holds the keys of :class:`~ssp_gym.wrappers.stats.SafetyInfo` as arrays
    over the sub-envs (``nan`` on padding rows of ``barrier_values``), with the ``_safety`` mask
    of vector infos; ``status`` may also be ``"autoreset"`` where the vector env ignored the
    action to reset that sub-env. When a sub-env's episode ends, ``info["safety_episode"]``
    holds its statistics (:class:`~ssp_gym.wrappers.EpisodeSafetyStats` keys), masked by
    ``info["_safety_episode"]``.

    Args:
        env: a vector env of *unfiltered* sub-envs (e.g. from ``gym.make_vec``).
        dynamics: a :class:`~ssp_gym.dynamics.ControlAffineODE`, a checkpoint path, or a
            :class:`~ssp_gym.safety.ControlAffine` (then ``state_fn`` and ``action_indices``).
            Default: the sub-envs' shipped position-only model.
        backend: the :class:`~ssp_gym.safety.BatchSafetyFilter` backend.
        state_fn: one sub-env observation -> model state (default: the model's selection,
            applied to the whole batch at once).
        invalid_action: ``"raise"`` a ``ValueError`` on a NaN or wrong-shaped action, or
            ``"brake"``: zero motion for that sub-env, flagged (``fallback ==
            "invalid_action"``).
        barriers, gamma, env_zones, margin, action_indices, e_sdot, e_s, robust, sampled_data,
        curvature, unsafe_start, workspace, solver, record_timing, allow_model_mismatch: as for
        :class:`~ssp_gym.wrappers.SafetyFilterWrapper`, for every sub-env.
        adapt_bounds: bound adaptation (:mod:`ssp_gym.wrappers.adapt`) on the worst residual
            over the sub-envs (one set of bounds serves the batch).
        escape_deadlock: only ``False`` (the batched filter has no deadlock escape).
    """

    def __init__(
        self,
        env: VectorEnv,
        dynamics: Any = None,
        barriers: Sequence[Barrier] | None = None,
        gamma: float = 10.0,
        *,
        backend: str = "closed_form",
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
        escape_deadlock: bool = False,
        workspace: bool = True,
        solver: str = "auto",
        record_timing: bool = False,
        adapt_bounds: bool = True,
        allow_model_mismatch: bool = False,
    ) -> None:
        super().__init__(env)
        for name, value in (("invalid_action", invalid_action), ("unsafe_start", unsafe_start)):
            if value not in ON_BAD_INPUT:
                raise ValueError(f"{name} must be one of {ON_BAD_INPUT}, got {value!r}")
        if backend not in ("closed_form", "proxsuite_parallel"):
            raise ValueError(
                f"backend must be 'closed_form' or 'proxsuite_parallel', got {backend!r}")
        if sampled_data not in SAMPLED_DATA_MODES:
            raise ValueError(
                f"sampled_data must be one of {SAMPLED_DATA_MODES}, got {sampled_data!r}")
        if escape_deadlock:
            raise ValueError(
                "escape_deadlock=True is not supported by the batched filter; put "
                "SafetyFilterWrapper inside gym.make_vec(..., wrappers=[...]) for it"
            )
        if not (isinstance(gamma, (int, float)) and np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a positive number (1/s), got {gamma!r}")
        if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a non-negative number of metres, got {margin!r}")
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"the sub-envs' action space must be a 1-D Box, got {space}")
        self.backend = backend
        self.invalid_action = invalid_action
        self.unsafe_start = unsafe_start
        self.gamma = float(gamma)
        self.margin = float(margin)
        self.env_zones = bool(env_zones)
        self.workspace = bool(workspace)
        self.robust = bool(robust)
        self.sampled_data = sampled_data
        self.curvature = float(curvature)
        self.solver = solver
        self.record_timing = bool(record_timing)
        self.extra_barriers = list(barriers or [])
        self.autoreset_mode = AutoresetMode(
            env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        )
        n = self.num_envs
        self._low = space.low.astype(np.float64)
        self._high = space.high.astype(np.float64)
        self._act_shape = space.shape
        #: Whether the sub-envs implement :class:`ssp_gym.safety.SafetyEnv`.
        self.has_contract = all(self._has(name) for name in _CONTRACT)
        if not self.extra_barriers and not self.has_contract:
            raise ValueError(
                "VectorSafetyFilter needs something to enforce: the sub-envs publish no zones or "
                "workspace (ssp_gym.safety.SafetyEnv); pass barriers=[...]"
            )
        spec = env.get_attr("spec")[0]
        dt = float(env.get_attr("control_dt")[0]) if self._has("control_dt") else None
        plants = env.call("plant_config") if self._has("plant_config") else [None]
        if any(p != plants[0] for p in plants):
            raise ValueError("the sub-envs have different plant_config(): one model cannot fit "
                             f"them all ({plants})")
        self.plant = resolve_plant(
            env_id=getattr(spec, "id", None), observation_space=env.single_observation_space,
            action_space=space, control_dt=dt, kind="position", dynamics=dynamics,
            state_fn=state_fn, action_indices=action_indices, e_sdot=e_sdot, e_s=e_s,
            env_plant=plants[0], allow_model_mismatch=allow_model_mismatch,
        )
        if self.plant.mismatch:
            warnings.warn(
                "safety filter: the dynamics model was not fitted on these envs ("
                + "; ".join(self.plant.mismatch) + "); allow_model_mismatch=True: filtering "
                "with adaptive error bounds", RuntimeWarning, stacklevel=2)
        #: The bound adaptation, shared by the sub-envs (their worst residual per dimension:
        #: the batched QP has one set of bounds); ``None``: off.
        self.adapter: BoundAdapter | None = None
        if (adapt_bounds or self.plant.mismatch) and self.robust and self.plant.dt > 0:
            self.adapter = BoundAdapter(self.plant.e_sdot, self.plant.e_s, self.plant.dt,
                                        self.plant.n_state)
        self.model = self.plant.model
        self.action_indices = self.plant.action_indices
        self._geometry: list[Any] | None = None
        self._workspace: list[tuple[np.ndarray, np.ndarray] | None] = [None] * n
        if self.has_contract:
            # constant per sub-env (the arm's geometry and the workspace): read once
            self._geometry = list(env.call("tool_point_geometry"))
            if self.workspace:
                lows, highs = env.get_attr("workspace_low"), env.get_attr("workspace_high")
                self._workspace = [None if lo is None else (np.asarray(lo), np.asarray(hi))
                                   for lo, hi in zip(lows, highs)]
        self._versions = np.full(n, -1)
        #: Per in-process sub-env, the object its ``zones_version`` lives on (``None``: ask
        #: ``get_attr`` every step).
        self._version_owners: list[Any] | None = None
        base = env.unwrapped
        if self.has_contract and isinstance(base, SyncVectorEnv):
            self._version_owners = [_attr_owner(sub, "zones_version") for sub in base.envs]
        self._per_env: list[list[Barrier]] = [[] for _ in range(n)]
        self._counts = np.zeros(n, dtype=int)
        self._batch: BatchSafetyFilter | None = None
        self._obs: Any = None
        self._pending = np.zeros(n, dtype=bool)  # NEXT_STEP: reset instead of stepped next
        self._braking = np.zeros(n, dtype=bool)
        self._warned = np.zeros(n, dtype=bool)
        self._stats = [EpisodeSafetyStats() for _ in range(n)]
        #: Keeps every sub-env's zone rows on its moving zones (ssp_gym.wrappers.moving_zones).
        self.zone_follower = BatchZoneFollower(n)
        self._zone_specs: list[list[dict[str, Any]]] = [[] for _ in range(n)]
        self._has_zone_motion = self.has_contract and self._has("zone_motion")

    # ------------------------------------------------------------------ sub-env attributes
    def _has(self, name: str) -> bool:
        """Whether every sub-env (or a wrapper of it) has ``name``. Asked, never tried: an
        exception in an ``AsyncVectorEnv`` worker ends that worker."""
        return all(self.env.call("has_wrapper_attr", name))

    def _zone_versions(self) -> np.ndarray:
        """Every sub-env's current ``zones_version`` (module docstring: read where it lives in
        a ``SyncVectorEnv``, through ``get_attr`` otherwise)."""
        owners = self._version_owners
        if owners is None:
            return np.asarray(self.env.get_attr("zones_version"))
        return np.array([o.zones_version for o in owners])

    def _single_obs(self, obs: Any) -> list[Any]:
        return list(iterate(self.env.observation_space, obs))

    # ------------------------------------------------------------------ barriers per episode
    def _sub_env_barriers(self, which: np.ndarray) -> dict[int, list[Barrier]]:
        """The barriers of the sub-envs in ``which`` for their current zones."""
        idx = np.flatnonzero(which)
        if not self.has_contract:
            return {int(i): list(self.extra_barriers) for i in idx}
        specs = self.env.call("zone_specs") if self.env_zones else [[]] * self.num_envs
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
                workspace=self._workspace[i], margin=self.margin, extra=self.extra_barriers,
            )
        return out

    def _refresh(self, which: np.ndarray, versions: np.ndarray | None = None) -> None:
        """Rebuild the barrier rows of the sub-envs in ``which`` from their current zones."""
        if not np.any(which):
            return
        if versions is None and self.has_contract:
            versions = self._zone_versions()
        if versions is not None:
            self._versions[which] = versions[which]
        for i, bars in self._sub_env_barriers(which).items():
            self._per_env[i] = bars
        counts = np.array([len(b) for b in self._per_env])
        if not counts.max():
            raise ValueError("the safety layer has nothing to enforce: no sub-env has a zone, "
                             "a workspace or a barrier")
        width = int(counts.max())
        if self._batch is None or width != len(self._batch.single.barriers):
            rows = []
            for k in range(width):
                members = [b[k] if k < len(b) else None for b in self._per_env]
                first = next(m for m in members if m is not None)
                rows.append(PerSystemBarrier(
                    [InactiveBarrier(first.state_indices) if m is None else m for m in members]
                ))
            single = build_safety_filter(
                rows, self.plant, self._low, self._high, gamma=self.gamma, robust=self.robust,
                sampled_data=self.sampled_data, curvature=self.curvature, solver=self.solver)
            self._batch = BatchSafetyFilter(single, self.num_envs, backend=self.backend)
        else:
            for k, row in enumerate(self._batch.single.barriers):
                for i in np.flatnonzero(which):
                    bars = self._per_env[i]
                    row.set(int(i), bars[k] if k < len(bars) else InactiveBarrier(
                        row.state_indices))
            # a new configuration over the same rows: their per-system members changed
            self._batch.single = build_safety_filter(
                self._batch.single.barriers, self.plant, self._low, self._high,
                gamma=self.gamma, robust=self.robust, sampled_data=self.sampled_data,
                curvature=self.curvature, solver=self.solver)
        self._counts = counts
        if self.has_contract:  # moving zones: velocities and estimates of the rebuilt rows
            self.zone_follower.bind(which, self._per_env, self._zone_specs, self._zone_motion,
                                    self.plant.dt)
            self.zone_follower.apply(self._batch.single)

    def _zone_motion(self, i: int | None = None) -> Any:
        """Sub-env ``i``'s ``zone_motion_of`` arrays (every sub-env's, as a list, for
        ``i=None``); from its zone specs when the sub-envs have no ``zone_motion``."""
        if self._has_zone_motion:
            every = self.env.call("zone_motion")
        else:
            every = [zone_motion_of(_Specs(sp)) for sp in self.env.call("zone_specs")]
        return list(every) if i is None else every[i]

    def _start_episodes(self, which: np.ndarray) -> None:
        """New episodes in ``which``: fresh statistics, barriers, and the unsafe-start check."""
        if not np.any(which):
            return
        for i in np.flatnonzero(which):
            self._stats[i].reset()
        self._warned[which] = False
        self.zone_follower.reset(which)
        self._refresh(which)
        values = self._spatial_values(self._states(self._obs))
        inside = which & (values.min(axis=1) < 0)
        self._braking[which] = False
        if np.any(inside):
            msg = (f"sub-envs {np.flatnonzero(inside).tolist()} start inside a no-go zone or its "
                   "guard band; move the zone or the start")
            if self.unsafe_start == "raise":
                raise ValueError(msg)
            self._braking[inside] = True

    def _spatial_values(self, states: np.ndarray) -> np.ndarray:
        """``(N, r)`` every spatial row's value per sub-env (``inf`` on padding rows)."""
        single = self._batch.single
        cols = [np.asarray(row.value(states)) for row, behav in
                zip(single.barriers, single.behavioural) if not behav]
        values = np.stack(cols, axis=1) if cols else np.full((self.num_envs, 1), np.inf)
        real = np.arange(values.shape[1])[None, :] < self._counts[:, None]
        return np.where(real, values, np.inf)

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
        if self._batch is None:
            raise RuntimeError("call reset() first: the filter is built per episode")
        return self._batch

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
        self._pending[which] = False
        self._start_episodes(which)
        if self.adapter is not None and mask is None:
            # (shared by the sub-envs: only a reset of all restarts it)
            prior = None
            if self.plant.mismatch:  # no step may rely on the calibrated bounds
                f, g = self.model.fg(self._states(obs))
                prior = (np.abs(f) + np.abs(g) @ self._batch.single.action_bound).max(axis=0)
            self.adapter.reset(prior)
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        if self._batch is None:
            raise RuntimeError("call reset() before step()")
        n = self.num_envs
        if np.iscomplexobj(actions):
            raise TypeError("actions must be real, got a complex array")
        a = np.asarray(actions, dtype=np.float64)
        want = (n,) + self._act_shape
        if a.shape != want:
            raise ValueError(f"actions must have shape {want}, got {a.shape} (the safety "
                             "filter never passes such an action)")
        bad = ~np.all(np.isfinite(a), axis=1)
        if np.any(bad) and self.invalid_action == "raise":
            raise ValueError(f"the actions of sub-envs {np.flatnonzero(bad).tolist()} contain "
                             "NaN or inf (the safety filter never passes such an action)")
        if self.has_contract:  # zones changed since the rows were built (set_nogo)
            versions = self._zone_versions()
            changed = (versions != self._versions) & ~self._pending
            if np.any(changed):
                self._refresh(changed, versions)
        idx = self.action_indices
        nominal = np.clip(np.where(bad[:, None], 0.0, a), self._low, self._high)
        single = self._batch.single
        adapter = self.adapter
        if adapter is not None and self.robust:
            single.e_sdot, single.e_s = adapter.e_sdot, adapter.e_s
            if np.any(adapter.e_s > 0):
                single.needs_jacobian = True
            if single.gain_max != adapter.gain:
                single.gain_max = adapter.gain
        states = self._states(self._obs)
        res = self._batch.filter(states, nominal[:, idx], self.model)
        applied = nominal.copy()
        applied[:, idx] = res.actions
        status = np.array(res.status, dtype=object)
        fallback = np.array(res.fallback + [None], dtype=object)[:n]
        qp_status = np.array(res.qp_status, dtype=object)
        brake = bad | self._braking
        if np.any(brake):
            applied[np.ix_(brake, idx)] = np.clip(0.0, self._low[idx], self._high[idx])
            status[brake] = "fallback"
            fallback[brake] = np.where(bad[brake], "invalid_action", "unsafe_start")
            qp_status[brake] = "not_solved"
        skipped = self._pending.copy()
        status[skipped] = "autoreset"
        applied[skipped] = nominal[skipped]
        solve_time = res.solve_time

        obs, reward, terminated, truncated, info = self.env.step(
            applied.astype(self.single_action_space.dtype))
        self._obs = obs
        follower = self.zone_follower
        kept = ~skipped  # (sub-envs reset in this step get their zones in _start_episodes)
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            kept &= ~np.logical_or(terminated, truncated)
        follower.tick(kept)
        if follower.live:  # moving zones: their rows to where they are now
            follower.update(self._batch.single, self._zone_motion() if follower.declares else None,
                            kept)

        real = np.arange(len(self._batch.single.barriers))[None, :] < self._counts[:, None]
        spatial = real & ~self._batch.single.behavioural[None, :]
        min_b = np.where(spatial, res.barrier_values, np.inf).min(axis=1)
        min_b = np.where(brake, np.nan, min_b)
        intervened = ((np.max(np.abs(applied - nominal), axis=1) > CHANGE_TOL) | brake) & ~skipped
        collision = np.asarray(info.get("collision", np.zeros(n, dtype=bool)), dtype=bool)
        next_states = self._states(obs)
        after = self._spatial_values(next_states).min(axis=1)
        done = np.logical_or(terminated, truncated)
        # a sub-env reset inside this step (SAME_STEP) shows the new episode: not this step's
        fresh = done if self.autoreset_mode == AutoresetMode.SAME_STEP else np.zeros(n, bool)
        after = np.where(fresh, np.nan, after)
        violated = ((after < 0.0) | collision) & ~skipped
        stepped = ~(skipped | brake | fresh)
        if adapter is not None and np.any(stepped):
            f, g = self.model.fg(states[stepped])
            control = np.matmul(g, res.actions[stepped][:, :, None])[..., 0]
            adapter.observe(states[stepped], f + control, next_states[stepped], control)
        status[violated] = "violated"
        for i in np.flatnonzero(violated & ~self._warned):
            self._warned[i] = True
            warnings.warn(
                f"safety filter: sub-env {i}'s measured state is inside a no-go zone or its guard "
                "band, or it collided; the model or its error bounds do not hold for this env "
                "(info['safety']['status'] == 'violated'; warned once per episode)",
                RuntimeWarning, stacklevel=2)
        e_sdot, e_s = self._batch.single.e_sdot, self._batch.single.e_s
        safety: dict[str, Any] = {
            "nominal_action": nominal,
            "action": applied,
            "intervened": intervened,
            "status": status,
            "fallback": fallback,
            "qp_status": qp_status,
            "method": res.method,
            "barrier_values": np.where(real, res.barrier_values, np.nan),
            "min_spatial_barrier": min_b,
            "next_min_spatial_barrier": after,
            "active": res.active & real,
            "slack": res.slack,
            "max_violation": np.where(brake, np.nan, res.max_violation),
            "deadlock_escape": np.zeros(n, dtype=bool),
            "e_sdot": None if e_sdot is None else np.tile(e_sdot, (n, 1)),
            "e_s": None if e_s is None else np.tile(e_s, (n, 1)),
            "bounds_inflated": np.full(n, adapter is not None and adapter.inflated),
            "gain_max": np.full(n, single.gain_max),
            "identification": None,  # the vector filter does not identify the plant (yet)
        }
        if self.record_timing:
            safety["solve_time"] = np.full(n, solve_time)
        info["safety"] = safety
        info["_safety"] = np.ones(n, dtype=bool)
        episodes: dict[int, dict[str, float | int]] = {}
        for i in np.flatnonzero(~skipped):
            corr = float(np.linalg.norm(applied[i] - nominal[i]))
            self._stats[i].update(corr, bool(intervened[i]), float(min_b[i]),
                                  bool(collision[i]), str(status[i]), solve_time)
            if done[i]:
                episodes[int(i)] = self._stats[i].as_dict()
        if episodes:
            keys = next(iter(episodes.values())).keys()
            info["safety_episode"] = {
                k: np.array([episodes[i][k] if i in episodes else 0 for i in range(n)])
                for k in keys
            }
            info["_safety_episode"] = np.isin(np.arange(n), list(episodes))

        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            # the sub-envs reset in this step (their action was ignored) start a new episode
            self._start_episodes(skipped)
            self._pending = done & ~skipped
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            self._start_episodes(done)
        return obs, reward, terminated, truncated, info
