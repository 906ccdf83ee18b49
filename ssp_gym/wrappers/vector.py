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

The sub-envs' zones differ per episode (the default zone is placed on each episode's route), so
:class:`VectorSafetyFilter` reads every sub-env's zones, checked tool points and workspace with
``vec_env.get_attr`` / ``vec_env.call`` whenever that sub-env is reset, and rebuilds its
barriers. It does not re-derive them: each sub-env has a *shadow*
:class:`~ssp_gym.wrappers.SafetyFilterWrapper` built on a small stand-in env holding that
sub-env's copied attributes, and the batched filter takes the barriers and the configuration
(gain, bounds, sampled-data mode...) of the filter the shadow builds at reset. The batched QP is
therefore the per-sub-env wrapper's QP, whatever options the wrapper gets. Barriers are held per
system by :class:`PerSystemBarrier` (row ``i`` of a batch evaluated with sub-env ``i``'s
barrier), so one :class:`~ssp_gym.safety.SafetyFilter` configuration serves the whole batch;
sub-envs with fewer rows than the others get always-satisfied padding rows.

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

Not done by the batched filter (use the per-sub-env stack inside ``make_vec`` for these): what
:class:`~ssp_gym.wrappers.SafetyFilterWrapper` does around its QP at step time (an
:class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper` feeding grown bounds, a nominal-steering
heuristic such as the deadlock escape: off here, ``escape_deadlock=True`` is refused; compare
with per-sub-env wrappers made with ``escape_deadlock=False``), and the behavioural (task-space)
barrier.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import iterate

from ssp_gym.safety import Barrier, BatchSafetyFilter, SafetyFilter, Sphere
from ssp_gym.wrappers.layer import EpisodeSafetyStats, SafetyFilterWrapper, load_model

__all__ = ["VectorSafetyFilter", "PerSystemBarrier", "InactiveBarrier"]

StateFn = Callable[[Any], np.ndarray]


class InactiveBarrier(Barrier):
    """A barrier that is always satisfied (``b = 1``, zero derivatives): a padding row.

    Its CBF row is ``0 . a <= gamma``, which every action meets, so it never changes the QP.
    """

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.ones(x.shape[0]), np.zeros_like(x)

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        k = x.shape[1]
        return np.zeros((x.shape[0], k, k))

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        k = x.shape[0]
        return 1.0, np.zeros(k), np.zeros((k, k))

    def __repr__(self) -> str:
        return "InactiveBarrier()"


class PerSystemBarrier(Barrier):
    """One barrier row of a batch whose parameters differ per system.

    Evaluated on a batch ``(N, n)``, row ``i`` uses ``members[i]`` (sub-env ``i``'s zone). All
    members must read the same ``state_indices`` and agree on ``behavioural``. Replace a member
    with :meth:`set` when its sub-env starts a new episode.

    Evaluation is grouped, all exact: members equal to each other (e.g. the same workspace wall
    in every sub-env) in one vectorised call of the first; :class:`~ssp_gym.safety.Sphere` s
    (any centres and radii) by their closed form on stacked parameters; the rest member by
    member through their single-point ``point_all``.

    >>> import numpy as np
    >>> from ssp_gym.safety import Sphere
    >>> bar = PerSystemBarrier([Sphere([0, 0, 0], 0.1), Sphere([1, 0, 0], 0.1)])
    >>> bar.value(np.array([[0.2, 0, 0], [1.2, 0, 0]])).round(6).tolist()
    [0.03, 0.03]
    """

    def __init__(self, members: Sequence[Barrier]) -> None:
        members = list(members)
        if not members:
            raise ValueError("PerSystemBarrier needs one barrier per system")
        super().__init__(members[0].state_indices, behavioural=members[0].behavioural)
        self.members: list[Barrier] = []
        for m in members:
            self._check(m)
            self.members.append(m)
        self._groups: list[tuple[str, np.ndarray, Any]] | None = None

    def _check(self, member: Barrier) -> None:
        if member.state_indices != self.state_indices or member.behavioural != self.behavioural:
            raise ValueError(
                f"every member must read state {self.state_indices} and have behavioural="
                f"{self.behavioural}; got {member!r} ({member.state_indices}, "
                f"{member.behavioural})"
            )

    def set(self, i: int, member: Barrier) -> None:
        """Use ``member`` for system ``i`` from now on."""
        self._check(member)
        self.members[i] = member
        self._groups = None

    def _group(self) -> list[tuple[str, np.ndarray, Any]]:
        """``(kind, rows, data)`` groups: ``"same"`` (data: the barrier), ``"sphere"`` (data:
        centres and radii) and ``"point"`` (data: the members)."""
        if self._groups is not None:
            return self._groups
        groups: list[tuple[str, np.ndarray, Any]] = []
        left = list(range(len(self.members)))
        spheres: list[int] = []
        points: list[int] = []
        while left:
            i = left.pop(0)
            first = self.members[i]
            same = [i] + [j for j in left if _same_barrier(first, self.members[j])]
            left = [j for j in left if j not in same]
            if len(same) > 1:
                groups.append(("same", np.array(same), first))
            elif type(first) is Sphere:
                spheres.append(i)
            else:
                points.append(i)
        if spheres:
            members = [self.members[i] for i in spheres]
            groups.append(("sphere", np.array(spheres), (
                np.stack([m.center for m in members]), np.array([m.radius for m in members]))))
        if points:
            groups.append(("point", np.array(points), [self.members[i] for i in points]))
        self._groups = groups
        return groups

    def _rows(self, x: np.ndarray) -> None:
        if x.shape[0] != len(self.members):
            raise ValueError(
                f"a PerSystemBarrier of {len(self.members)} systems got a batch of {x.shape[0]}"
            )

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._rows(x)
        n, k = x.shape
        v = np.empty(n)
        g = np.empty((n, k))
        h = np.empty((n, k, k))
        for kind, rows, data in self._group():
            if kind == "same":
                v[rows], g[rows], h[rows] = data.local_all(x[rows])
            elif kind == "sphere":
                centers, radii = data
                w = x[rows] - centers
                v[rows] = np.einsum("ij,ij->i", w, w) - radii**2
                g[rows] = 2.0 * w
                h[rows] = 2.0 * np.eye(k)
            else:
                for r, member in zip(rows.tolist(), data):
                    v[r], g[r], h[r] = member.point_all(x[r])
        return v, g, h

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, g, _ = self.local_all(x)
        return v, g

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self.local_all(x)[2]

    def __repr__(self) -> str:
        return f"PerSystemBarrier({self.members!r})"


def _same_barrier(a: Barrier, b: Barrier) -> bool:
    """Whether two barriers are the same function (same class, equal attributes)."""
    if a is b:
        return True
    if type(a) is not type(b):
        return False
    va, vb = vars(a), vars(b)
    if va.keys() != vb.keys():
        return False
    for key, x in va.items():
        y = vb[key]
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (np.shape(x) == np.shape(y) and np.array_equal(x, y)):
                return False
        elif isinstance(x, (int, float, str, bool, tuple, type(None))):
            if x != y:
                return False
        elif x is not y:
            return False
    return True


def _resolve_model(vec_env: VectorEnv, dynamics: Any) -> Any:
    """The sub-envs' shipped position-only model (``SafetyFilterWrapper``'s default for spatial
    barriers) unless ``dynamics`` is given (see :func:`~ssp_gym.wrappers.layer.load_model`)."""
    env_id = getattr(vec_env.get_attr("spec")[0], "id", None) if dynamics is None else None
    return load_model(dynamics, env_id, position_only=True)


class _SubEnvView(gym.Env):
    """What a :class:`~ssp_gym.wrappers.SafetyFilterWrapper` reads from an env (id, spaces,
    zones, checked tool points, workspace, control period, the first observation), copied from
    one sub-env of a vector env. It never steps."""

    def __init__(self, spec: Any, observation_space: gym.Space, action_space: gym.Space,
                 control_dt: float | None) -> None:
        self.spec = spec
        self.observation_space = observation_space
        self.action_space = action_space
        if control_dt is not None:
            self.control_dt = control_dt
        self.zones: list[Any] = []
        self._offsets = np.zeros((1, 3))
        self._geometry: dict[str, Any] | None = None
        self._obs: Any = None

    def tool_point_offsets(self) -> np.ndarray:
        return self._offsets

    def tool_point_geometry(self) -> dict[str, Any] | None:
        # the sub-env's geometry, or None when it has none (tool_point_barriers then falls back)
        return self._geometry

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        return self._obs, {}

    def step(self, action: Any):  # pragma: no cover - the shadow wrapper never steps
        raise RuntimeError("a sub-env view does not step")


class VectorSafetyFilter(VectorWrapper):
    """Filter the actions of every sub-env with one batched robust CBF-QP call per step.

    The QP of :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (by default: the sub-envs' own
    no-go zones, the shipped position-only model and its bounds, the jaw passed through), solved
    for all sub-envs at once by :class:`~ssp_gym.safety.BatchSafetyFilter`. See the module
    docstring for how barriers follow each sub-env's episode and for the autoreset modes.

    ``info["safety"]`` holds arrays over the sub-envs: ``nominal_action`` and ``action``
    ``(N, act_dim)``, ``intervened`` ``(N,)``, ``status`` (``"ok"``, ``"relaxed"``,
    ``"fallback"``, or ``"autoreset"`` where the vector env ignored the action to reset that
    sub-env), ``fallback``, ``method`` (``"closed_form"``/``"proxsuite"``),
    ``barrier_values`` ``(N, r)`` (``nan`` on padding rows), ``min_spatial_barrier`` ``(N,)`` and
    ``solve_time`` (of the one batched call, seconds, repeated per sub-env), with the
    ``_safety`` mask of vector infos. When a sub-env's episode ends, ``info["safety_episode"]``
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
        action_indices: env action entries of the model's action (default: the model's).
        invalid_action: ``"raise"`` a ``ValueError`` on a NaN or wrong-shaped action, or
            ``"brake"``: zero motion for that sub-env, flagged (``fallback ==
            "invalid_action"``).
        **filter_kwargs: everything else :class:`~ssp_gym.wrappers.SafetyFilterWrapper` takes
            (``barriers``, ``gamma``, ``margin``, ``robust``, ``unsafe_start``, ...), applied to
            every sub-env.
    """

    def __init__(
        self,
        env: VectorEnv,
        dynamics: Any = None,
        *,
        backend: str = "closed_form",
        state_fn: StateFn | None = None,
        action_indices: Sequence[int] | None = None,
        invalid_action: str = "raise",
        **filter_kwargs: Any,
    ) -> None:
        super().__init__(env)
        if invalid_action not in ("raise", "brake"):
            raise ValueError(f"invalid_action must be 'raise' or 'brake', got {invalid_action!r}")
        if backend not in ("closed_form", "proxsuite_parallel"):
            raise ValueError(
                f"backend must be 'closed_form' or 'proxsuite_parallel', got {backend!r}")
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"the sub-envs' action space must be a 1-D Box, got {space}")
        self.backend = backend
        self.invalid_action = invalid_action
        self.autoreset_mode = AutoresetMode(
            env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        )
        n = self.num_envs
        self._low = space.low.astype(np.float64)
        self._high = space.high.astype(np.float64)
        self._act_shape = space.shape
        model = _resolve_model(env, dynamics)
        self.model_source = model
        self.model = model.numpy() if hasattr(model, "numpy") and hasattr(model, "save") else model
        self._batch_state = state_fn is None and hasattr(model, "select_state")
        self.state_fn: StateFn | None = state_fn or getattr(model, "select_state", None)
        if self.state_fn is None:
            raise ValueError("give state_fn=<observation -> state> for a model that has no "
                             "select_state()")
        idx = action_indices if action_indices is not None else getattr(
            self.model, "action_indices", None)
        if idx is None:
            raise ValueError("give action_indices=<env action entries the model's action is>")
        self.action_indices = np.asarray(idx, dtype=int)

        spec = env.get_attr("spec")[0]
        dt = float(env.get_attr("control_dt")[0]) if self._has("control_dt") else None
        self._views = [
            _SubEnvView(spec, env.single_observation_space, space, dt) for _ in range(n)
        ]
        self._workspace = self._fetch_workspace()
        self._zoned = self._has("zones")
        if "escape_deadlock" in inspect.signature(SafetyFilterWrapper.__init__).parameters:
            # a step-time heuristic of the per-env wrapper that the batched QP does not run:
            # off here (so the shadows describe what is done), refused if asked for
            if filter_kwargs.setdefault("escape_deadlock", False):
                raise ValueError(
                    "escape_deadlock=True is not supported by the batched filter; put "
                    "SafetyFilterWrapper inside gym.make_vec(..., wrappers=[...]) for it"
                )
        self._shadows = [
            SafetyFilterWrapper(
                view, dynamics=model, state_fn=state_fn, action_indices=action_indices,
                invalid_action=invalid_action, **filter_kwargs,
            )
            for view in self._views
        ]
        self._rows: list[PerSystemBarrier] = []
        self._counts = np.zeros(n, dtype=int)
        self._batch: BatchSafetyFilter | None = None
        self._offsets_route: str | None = None
        self._tool_geometry: list[dict[str, Any]] | None = None
        self._obs: Any = None
        self._pending = np.zeros(n, dtype=bool)  # NEXT_STEP: reset instead of stepped next
        self._braking = np.zeros(n, dtype=bool)
        self._stats = [EpisodeSafetyStats() for _ in range(n)]

    # ------------------------------------------------------------------ sub-env attributes
    def _has(self, name: str) -> bool:
        """Whether every sub-env (or a wrapper of it) has ``name``. Asked, never tried: an
        exception in an ``AsyncVectorEnv`` worker ends that worker."""
        return all(self.env.call("has_wrapper_attr", name))

    def _fetch_workspace(self) -> tuple[Any, Any] | None:
        if not (self._has("workspace_low") and self._has("workspace_high")):
            return None
        low = self.env.get_attr("workspace_low")
        high = self.env.get_attr("workspace_high")
        for view, lo, hi in zip(self._views, low, high):
            view.workspace_low = np.asarray(lo, dtype=np.float64)
            view.workspace_high = np.asarray(hi, dtype=np.float64)
        return low, high

    def _offsets(self) -> list[np.ndarray]:
        """Every sub-env's checked tool points relative to its tip, as
        :func:`~ssp_gym.wrappers.zones.tool_point_offsets` computes them inside one env."""
        n = self.num_envs
        if self._offsets_route is None:
            if self._has("tool_point_offsets"):
                self._offsets_route = "tool_point_offsets"
            elif self._has("_tool_points_now") and self._has("_tip"):
                self._offsets_route = "_tool_points_now"
            else:
                self._offsets_route = "tip_only"
        if self._offsets_route == "tool_point_offsets":
            return [np.asarray(o, dtype=np.float64) for o in self.env.call("tool_point_offsets")]
        if self._offsets_route == "_tool_points_now":
            pts = self.env.call("_tool_points_now")
            tips = self.env.get_attr("_tip")
            return [np.asarray(p, dtype=np.float64) - np.asarray(t, dtype=np.float64)
                    for p, t in zip(pts, tips)]
        return [np.zeros((1, 3)) for _ in range(n)]

    def _single_obs(self, obs: Any) -> list[Any]:
        return list(iterate(self.env.observation_space, obs))

    # ------------------------------------------------------------------ barriers per episode
    def _refresh(self, which: np.ndarray) -> None:
        """Rebuild the barriers of the sub-envs in ``which`` from their current episode."""
        if not np.any(which):
            return
        n = self.num_envs
        # sub-envs without zones (not SSP envs) rely on the barriers given
        zones = self.env.get_attr("zones") if self._zoned else [[] for _ in range(n)]
        offsets = self._offsets()
        if self._tool_geometry is None and self._has("tool_point_geometry"):
            # constant per env (the workspace and the arm's geometry): fetched once
            self._tool_geometry = list(self.env.call("tool_point_geometry"))
        singles = self._single_obs(self._obs)
        per_env: dict[int, list[Barrier]] = {}
        for i in np.flatnonzero(which):
            view = self._views[i]
            view.zones = list(zones[i])
            view._offsets = offsets[i]
            view._geometry = None if self._tool_geometry is None else self._tool_geometry[i]
            view._obs = singles[i]
            _, info = self._shadows[i].reset()  # builds the wrapper's filter for this episode
            self._braking[i] = "safety_warning" in info  # unsafe_start="brake" and inside
            per_env[int(i)] = list(self._shadows[i].safety_filter.barriers)
        counts = self._counts.copy()
        for i, bars in per_env.items():
            counts[i] = len(bars)
        width = int(counts.max())
        if self._batch is None or width != len(self._rows):
            old = self._rows
            rows = []
            for k in range(width):
                members: list[Barrier | None] = []
                for i in range(n):
                    if i in per_env:
                        members.append(per_env[i][k] if k < counts[i] else None)
                    elif k < len(old) and k < self._counts[i]:
                        members.append(old[k].members[i])
                    else:
                        members.append(None)
                first = next(m for m in members if m is not None)
                rows.append(PerSystemBarrier(
                    [InactiveBarrier(first.state_indices) if m is None else m for m in members]
                ))
            self._rows = rows
            self._batch = BatchSafetyFilter(self._configured(rows), n, backend=self.backend)
        else:
            for k, row in enumerate(self._rows):
                for i, bars in per_env.items():
                    row.set(i, bars[k] if k < counts[i] else InactiveBarrier(row.state_indices))
            self._batch.single = self._configured(self._rows)
        self._counts = counts

    def _configured(self, rows: list[PerSystemBarrier]) -> SafetyFilter:
        """A :class:`SafetyFilter` over ``rows`` configured as the shadow wrappers' filters."""
        ref = self._shadows[0].safety_filter
        return SafetyFilter(
            rows, ref.low, ref.high, gamma=ref.gamma, e_sdot=ref.e_sdot, e_s=ref.e_s,
            dt=ref.dt, curvature=ref.curvature, dual=ref.dual, e_sdot_l1=ref.e_sdot_l1,
            slack_weight=ref._slack_weight, fallback=ref._fallback, n_state=ref.n_state,
            tol=ref.tol,
        )

    def _states(self, obs: Any) -> np.ndarray:
        if self._batch_state:
            s = np.asarray(self.state_fn(obs), dtype=np.float64)
        else:
            s = np.stack([np.asarray(self.state_fn(o), dtype=np.float64)
                          for o in self._single_obs(obs)])
        if s.shape != (self.num_envs, self.model.n_state):
            raise ValueError(
                f"the states have shape {s.shape}; expected ({self.num_envs}, "
                f"{self.model.n_state})"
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
        if mask is not None:
            mask = np.array(mask, dtype=bool)
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        which = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, bool)
        self._pending[which] = False
        for i in np.flatnonzero(which):
            self._stats[i].reset()
        self._refresh(which)
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        if self._batch is None:
            raise RuntimeError("call reset() before step()")
        n = self.num_envs
        a = np.asarray(actions, dtype=np.float64)
        want = (n,) + self._act_shape
        if a.shape != want:
            raise ValueError(f"actions must have shape {want}, got {a.shape} (the safety "
                             "filter never passes such an action)")
        bad = ~np.all(np.isfinite(a), axis=1)
        if np.any(bad) and self.invalid_action == "raise":
            raise ValueError(f"the actions of sub-envs {np.flatnonzero(bad).tolist()} contain "
                             "NaN or inf (the safety filter never passes such an action)")
        idx = self.action_indices
        nominal = np.clip(np.where(bad[:, None], 0.0, a), self._low, self._high)
        res = self._batch.filter(self._states(self._obs), nominal[:, idx], self.model)
        applied = nominal.copy()
        applied[:, idx] = res.actions
        status = np.array(res.status, dtype=object)
        fallback = np.array(res.fallback + [None], dtype=object)[:n]
        brake = bad | self._braking
        if np.any(brake):
            applied[np.ix_(brake, idx)] = np.clip(0.0, self._low[idx], self._high[idx])
            status[brake] = "fallback"
            fallback[brake] = np.where(bad[brake], "invalid_action", "unsafe_start")
        skipped = self._pending.copy()
        status[skipped] = "autoreset"
        applied[skipped] = nominal[skipped]

        obs, reward, terminated, truncated, info = self.env.step(
            applied.astype(self.single_action_space.dtype))
        self._obs = obs

        real = np.arange(len(self._rows))[None, :] < self._counts[:, None]  # not padding
        min_b = np.where(real, res.barrier_values, np.inf).min(axis=1)
        min_b = np.where(brake, np.nan, min_b)
        intervened = ((np.max(np.abs(applied - nominal), axis=1) > 1e-9) | brake) & ~skipped
        info["safety"] = {
            "nominal_action": nominal,
            "action": applied,
            "intervened": intervened,
            "status": status,
            "fallback": fallback,
            "method": res.method,
            "solve_time": np.full(n, res.solve_time),
            "barrier_values": np.where(real, res.barrier_values, np.nan),
            "min_spatial_barrier": min_b,
        }
        info["_safety"] = np.ones(n, dtype=bool)
        done = np.logical_or(terminated, truncated)
        collision = np.asarray(info.get("collision", np.zeros(n, dtype=bool)), dtype=bool)
        episodes: dict[int, dict[str, float | int]] = {}
        for i in np.flatnonzero(~skipped):
            corr = float(np.linalg.norm(applied[i] - nominal[i]))
            self._stats[i].update(
                corr, bool(intervened[i]), float(min_b[i]) if not np.isnan(min_b[i]) else math.inf,
                bool(collision[i]), str(status[i]),
            )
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
            for i in np.flatnonzero(skipped):
                self._stats[i].reset()
            self._refresh(skipped)
            self._pending = done & ~skipped
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            for i in np.flatnonzero(done):
                self._stats[i].reset()
            self._refresh(done)
        return obs, reward, terminated, truncated, info
