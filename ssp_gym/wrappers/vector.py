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
:class:`VectorSafetyFilter` reads every sub-env's zones and checked tool points with
``vec_env.get_attr`` / ``vec_env.call`` and rebuilds that sub-env's barriers whenever it is
reset. Barriers are held per system by :class:`PerSystemBarrier` (row ``i`` of a batch evaluated
with sub-env ``i``'s zone), so one :class:`~ssp_gym.safety.SafetyFilter` configuration serves the
whole batch; sub-envs with fewer zones than the others get always-satisfied padding rows.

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

Not supported here: an :class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper` feeding the batched
filter, and the behavioural (task-space) barrier; use the per-sub-env stack inside
``make_vec`` for those.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from ssp_gym.safety import Barrier, BatchSafetyFilter, ControlAffine, SafetyFilter
from ssp_gym.wrappers.layer import EpisodeSafetyStats
from ssp_gym.wrappers.zones import zone_barriers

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

    def _rows(self, x: np.ndarray) -> None:
        if x.shape[0] != len(self.members):
            raise ValueError(
                f"a PerSystemBarrier of {len(self.members)} systems got a batch of {x.shape[0]}"
            )

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._rows(x)
        parts = [m.local_value_gradient(x[i : i + 1]) for i, m in enumerate(self.members)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._rows(x)
        parts = [m.local_all(x[i : i + 1]) for i, m in enumerate(self.members)]
        return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))  # type: ignore[return-value]

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self.local_all(x)[2]

    def __repr__(self) -> str:
        return f"PerSystemBarrier({self.members!r})"


def _resolve_model(vec_env: VectorEnv, dynamics: Any) -> Any:
    """``None`` -> the sub-envs' shipped position-only model (as ``SafetyFilterWrapper``'s
    default for spatial barriers); a path -> a loaded checkpoint; anything else as it is."""
    if dynamics is None:
        spec = vec_env.get_attr("spec")[0]
        env_id = getattr(spec, "id", None)
        if env_id is None:
            raise ValueError(
                "no dynamics model given and the sub-envs have no registered id to find a "
                "shipped model for; pass dynamics=<ControlAffineODE or ControlAffine model>"
            )
        from ssp_gym.dynamics import pretrained

        return pretrained(env_id, position_only=True)
    if isinstance(dynamics, str):
        from ssp_gym.dynamics import ControlAffineODE

        return ControlAffineODE.load(dynamics)
    return dynamics


class VectorSafetyFilter(VectorWrapper):
    """Filter the actions of every sub-env with one batched robust CBF-QP call per step.

    The same filter as :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (spatial barriers: the
    sub-envs' own no-go zones, the shipped position-only model and its bounds, the jaw passed
    through), solved for all sub-envs at once by :class:`~ssp_gym.safety.BatchSafetyFilter`.
    See the module docstring for the autoreset modes.

    ``info["safety"]`` holds arrays over the sub-envs: ``nominal_action`` and ``action``
    ``(N, act_dim)``, ``intervened`` ``(N,)``, ``status`` (``"ok"``, ``"relaxed"``,
    ``"fallback"`` or ``"autoreset"``), ``fallback``, ``method``, ``barrier_values`` ``(N, r)``
    (padding rows are ``nan``), ``min_spatial_barrier`` ``(N,)`` and ``solve_time`` (the one
    batched call, seconds, the same for every sub-env), with the ``_safety`` mask of vector
    infos. At the end of a sub-env's episode ``info["safety_episode"]`` holds its statistics
    (as :class:`~ssp_gym.wrappers.EpisodeSafetyStats`), masked by ``info["_safety_episode"]``.

    Args:
        env: a vector env of unfiltered sub-envs (e.g. from ``gym.make_vec``).
        dynamics: a :class:`~ssp_gym.dynamics.ControlAffineODE`, a checkpoint path, or a
            :class:`~ssp_gym.safety.ControlAffine` that accepts batches (then ``state_fn`` and
            ``action_indices`` are needed). Default: the sub-envs' shipped position-only model.
        barriers: extra barriers on the model state, the same for every sub-env.
        gamma: CBF gain (1/s).
        env_zones: use each sub-env's no-go zones as barriers.
        margin: guard band (metres) around every zone.
        state_fn: batched observation -> states ``(N, n)`` (default: the model's selection).
        action_indices, e_sdot, e_s, robust, sampled_data, curvature: as for
            :class:`~ssp_gym.wrappers.SafetyFilterWrapper`.
        backend: :class:`~ssp_gym.safety.BatchSafetyFilter` backend.
        invalid_action: ``"raise"`` a ``ValueError`` for a NaN or wrong-shaped action row, or
            ``"brake"``: zero motion for that sub-env, flagged (``fallback == "invalid_action"``).
        unsafe_start: the same choice when a sub-env's episode starts inside a zone.
    """

    def __init__(
        self,
        env: VectorEnv,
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
        sampled_data: bool = True,
        curvature: float = 0.0,
        backend: str = "closed_form",
        invalid_action: str = "raise",
        unsafe_start: str = "raise",
    ) -> None:
        super().__init__(env)
        if invalid_action not in ("raise", "brake"):
            raise ValueError(f"invalid_action must be 'raise' or 'brake', got {invalid_action!r}")
        if unsafe_start not in ("raise", "brake"):
            raise ValueError(f"unsafe_start must be 'raise' or 'brake', got {unsafe_start!r}")
        if not (np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a positive number (1/s), got {gamma}")
        if margin < 0 or not np.isfinite(margin):
            raise ValueError(f"margin must be >= 0 metres, got {margin}")
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"the sub-envs' action space must be a 1-D Box, got {space}")
        self.gamma = float(gamma)
        self.env_zones = bool(env_zones)
        self.margin = float(margin)
        self.extra_barriers = list(barriers or [])
        self.robust = bool(robust)
        self.sampled_data = bool(sampled_data)
        self.curvature = float(curvature)
        self.backend = backend
        self.invalid_action = invalid_action
        self.unsafe_start = unsafe_start
        self.autoreset_mode = AutoresetMode(
            env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        )
        n = self.num_envs
        self._low = space.low.astype(np.float64)
        self._high = space.high.astype(np.float64)
        self._act_shape = space.shape

        model = _resolve_model(env, dynamics)
        if hasattr(model, "check_compatible"):
            # the sub-envs share spaces and id: check against one of them through its spec
            self._check_model(model)
        fast = model.numpy() if hasattr(model, "numpy") and hasattr(model, "save") else model
        if not isinstance(fast, ControlAffine):
            raise ValueError(
                f"dynamics must be a ControlAffineODE or offer fg()/fg_jacobian() "
                f"(ssp_gym.safety.ControlAffine), got {type(model).__name__}"
            )
        bounds = getattr(model, "bounds", None)
        if bounds is not None:
            e_sdot = bounds.e_sdot if e_sdot is None else e_sdot
            e_s = bounds.e_s if e_s is None else e_s
        self.model = fast
        self.state_fn: StateFn = state_fn or getattr(model, "select_state", None)
        if self.state_fn is None:
            raise ValueError("give state_fn=<observation -> state> for a model that has no "
                             "select_state()")
        idx = action_indices if action_indices is not None else getattr(
            fast, "action_indices", None)
        if idx is None:
            raise ValueError("give action_indices=<env action entries the model's action is>")
        self.action_indices = np.asarray(idx, dtype=int)
        if self.action_indices.size != fast.n_action or np.any(self.action_indices < 0) or (
            np.any(self.action_indices >= space.shape[0])
        ):
            raise ValueError(
                f"action_indices {self.action_indices.tolist()} must pick {fast.n_action} "
                f"entries of the sub-envs' {space.shape[0]}-D action"
            )
        self.e_sdot = None if e_sdot is None else np.asarray(e_sdot, dtype=np.float64)
        self.e_s = None if e_s is None else np.asarray(e_s, dtype=np.float64)
        dt = getattr(fast, "control_dt", None)
        if dt is None:
            dt = float(env.get_attr("control_dt")[0])
        self.dt = float(dt)
        if not self.extra_barriers and not self.env_zones:
            raise ValueError("VectorSafetyFilter needs something to enforce: give barriers=[...] "
                             "or keep env_zones=True")

        self._rows: list[PerSystemBarrier] = []
        self._counts = np.zeros(n, dtype=int)
        self._batch: BatchSafetyFilter | None = None
        self._offsets_route: str | None = None
        self._obs: Any = None
        self._pending = np.zeros(n, dtype=bool)  # NEXT_STEP: reset instead of stepped next
        self._braking = np.zeros(n, dtype=bool)
        self._stats = [EpisodeSafetyStats() for _ in range(n)]

    # ------------------------------------------------------------------ model and barriers
    def _check_model(self, model: Any) -> None:
        """``model.check_compatible`` on a stand-in with the sub-envs' id and spaces."""
        stand_in = gym.Env()
        stand_in.spec = self.env.get_attr("spec")[0]
        stand_in.observation_space = self.env.single_observation_space
        stand_in.action_space = self.env.single_action_space
        model.check_compatible(stand_in)

    def _offsets(self) -> list[np.ndarray]:
        """Every sub-env's checked tool points relative to its tip, as
        :func:`~ssp_gym.wrappers.zones.tool_point_offsets` computes them inside one env."""
        n = self.num_envs
        routes = [self._offsets_route] if self._offsets_route else [
            "tool_point_offsets", "_tool_points_now", "tip_only"]
        for route in routes:
            try:
                if route == "tool_point_offsets":
                    out = [np.asarray(o, dtype=np.float64) for o in self.env.call(route)]
                elif route == "_tool_points_now":
                    pts = self.env.call("_tool_points_now")
                    tips = self.env.get_attr("_tip")
                    out = [np.asarray(p, dtype=np.float64) - np.asarray(t) for p, t in
                           zip(pts, tips)]
                else:
                    out = [np.zeros((1, 3)) for _ in range(n)]
            except Exception:  # noqa: BLE001 - the attribute does not exist in the sub-envs
                continue
            self._offsets_route = route
            return out
        raise RuntimeError("unreachable")  # pragma: no cover

    def _refresh(self, which: np.ndarray) -> None:
        """Rebuild the barriers of the sub-envs in ``which`` from their current episode."""
        if not np.any(which):
            return
        n = self.num_envs
        per_env: list[list[Barrier]] = [[] for _ in range(n)]
        if self.env_zones:
            zones = self.env.get_attr("zones")
            offsets = self._offsets()
            for i in np.flatnonzero(which):
                per_env[i] = zone_barriers(list(zones[i]), offsets[i], self.margin)
        for i in np.flatnonzero(which):
            per_env[i] = list(self.extra_barriers) + per_env[i]
            if not per_env[i]:
                raise ValueError(
                    f"sub-env {i} has no no-go zones and no barriers were given: nothing to "
                    "enforce (make the envs with nogo='sphere'/'cylinder'/... or pass barriers)"
                )
            if any(b.behavioural for b in per_env[i]):
                raise ValueError("VectorSafetyFilter filters spatial barriers only")
        counts = self._counts.copy()
        counts[which] = [len(per_env[i]) for i in np.flatnonzero(which)]
        width = int(counts.max())
        pad = InactiveBarrier((0, 1, 2))
        if self._batch is None or width != len(self._rows) or any(
            per_env[i][k].state_indices != self._rows[k].state_indices
            for i in np.flatnonzero(which) for k in range(min(counts[i], len(self._rows)))
        ):
            # new layout: rebuild every row (the other sub-envs keep their current barriers)
            old = self._rows
            rows = []
            for k in range(width):
                members: list[Barrier] = []
                for i in range(n):
                    if which[i]:
                        src = per_env[i]
                        members.append(src[k] if k < len(src) else pad)
                    elif k < len(old) and k < self._counts[i]:
                        members.append(old[k].members[i])
                    else:
                        members.append(pad)
                if any(m is not pad for m in members):
                    idx = next(m for m in members if m is not pad).state_indices
                    members = [InactiveBarrier(idx) if m is pad else m for m in members]
                rows.append(PerSystemBarrier(members))
            self._rows = rows
            single = SafetyFilter(
                rows,
                self._low[self.action_indices],
                self._high[self.action_indices],
                gamma=self.gamma,
                e_sdot=self.e_sdot if self.robust else None,
                e_s=self.e_s if self.robust else None,
                dt=self.dt if self.sampled_data else 0.0,
                curvature=self.curvature,
                n_state=self.model.n_state,
            )
            self._batch = BatchSafetyFilter(single, n, backend=self.backend)
        else:
            for k, row in enumerate(self._rows):
                for i in np.flatnonzero(which):
                    src = per_env[i]
                    row.set(int(i), src[k] if k < len(src) else InactiveBarrier(
                        row.state_indices))
        self._counts = counts
        self._check_start(which)

    def _check_start(self, which: np.ndarray) -> None:
        s = self._states(self._obs)
        for i in np.flatnonzero(which):
            self._braking[i] = False
            values = [float(r.members[i].value(s[i])) for r in self._rows[: self._counts[i]]]
            if values and min(values) < 0:
                msg = (f"sub-env {i}'s episode starts inside a no-go zone (barrier value "
                       f"{min(values):.3g} < 0 at state {np.round(s[i], 4).tolist()})")
                if self.unsafe_start == "raise":
                    raise ValueError(msg)
                self._braking[i] = True

    def _states(self, obs: Any) -> np.ndarray:
        s = np.asarray(self.state_fn(obs), dtype=np.float64)
        if s.shape != (self.num_envs, self.model.n_state):
            raise ValueError(
                f"state_fn returned shape {s.shape}; expected ({self.num_envs}, "
                f"{self.model.n_state}) for the batched observation"
            )
        return s

    # ------------------------------------------------------------------ vector env API
    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        mask = None if options is None else options.get("reset_mask")
        which = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, bool)
        self._pending[which] = False
        for i in np.flatnonzero(which):
            self._stats[i].reset()
        self._refresh(which)
        return obs, info

    @property
    def safety_filter(self) -> BatchSafetyFilter:
        """The current :class:`~ssp_gym.safety.BatchSafetyFilter` (after ``reset``)."""
        if self._batch is None:
            raise RuntimeError("call reset() first: the filter is built per episode")
        return self._batch

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        if self._batch is None:
            raise RuntimeError("call reset() before step()")
        n = self.num_envs
        a = np.asarray(actions, dtype=np.float64)
        want = (n,) + self._act_shape
        if a.shape != want:
            if self.invalid_action == "raise" or a.size != int(np.prod(want)):
                raise ValueError(f"actions must have shape {want}, got {a.shape} (the safety "
                                 "filter never passes such an action)")
            a = a.reshape(want)
        bad = ~np.all(np.isfinite(a), axis=1)
        if np.any(bad) and self.invalid_action == "raise":
            raise ValueError(f"actions of sub-envs {np.flatnonzero(bad).tolist()} contain NaN "
                             "or inf (the safety filter never passes such an action)")
        idx = self.action_indices
        nominal = np.clip(np.where(bad[:, None], 0.0, a), self._low, self._high)
        s = self._states(self._obs)
        res = self._batch.filter(s, nominal[:, idx], self.model)
        applied = nominal.copy()
        applied[:, idx] = res.actions
        status = res.status.astype(object)
        fallback = np.array(res.fallback, dtype=object)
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
        values = np.where(real, res.barrier_values, np.nan)
        min_b = np.where(real, res.barrier_values, np.inf).min(axis=1)
        min_b = np.where(brake, np.nan, min_b)
        intervened = (np.max(np.abs(applied - nominal), axis=1) > 1e-9) | brake
        intervened &= ~skipped
        info["safety"] = {
            "nominal_action": nominal,
            "action": applied,
            "intervened": intervened,
            "status": status,
            "fallback": fallback,
            "method": res.method,
            "solve_time": np.full(n, res.solve_time),
            "barrier_values": values,
            "min_spatial_barrier": min_b,
        }
        info["_safety"] = np.ones(n, dtype=bool)
        done = np.logical_or(terminated, truncated)
        collision = info.get("collision", np.zeros(n, dtype=bool))
        ended = np.zeros(n, dtype=bool)
        episode: list[dict[str, float | int] | None] = [None] * n
        for i in range(n):
            if skipped[i]:
                continue
            corr = float(np.linalg.norm(applied[i] - nominal[i]))
            self._stats[i].update(
                corr, bool(intervened[i]), float(min_b[i]) if np.isfinite(min_b[i]) else math.inf,
                bool(collision[i]), str(status[i]),
            )
            if done[i]:
                episode[i] = self._stats[i].as_dict()
                ended[i] = True
        if np.any(ended):
            keys = next(e for e in episode if e is not None).keys()
            info["safety_episode"] = {
                k: np.array([e[k] if e is not None else 0 for e in episode]) for k in keys
            }
            info["_safety_episode"] = ended

        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            # sub-envs reset in this step (their action was ignored) start a new episode
            for i in np.flatnonzero(skipped):
                self._stats[i].reset()
            self._refresh(skipped)
            self._pending = done.copy()
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            for i in np.flatnonzero(done):
                self._stats[i].reset()
            self._refresh(done)
        return obs, reward, terminated, truncated, info
