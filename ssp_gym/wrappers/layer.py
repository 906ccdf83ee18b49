"""The safety layer as Gymnasium wrappers: one robust CBF-QP per step for the whole stack.

:class:`SafetyFilterWrapper` (spatial barriers: the env's no-go zones or barriers you give) and
:class:`TaskSpaceWrapper` (the behavioural barrier around the demonstrations) are both *safety
layers*. Each works alone. Stacked, in either order and with other wrappers between them, the
outermost layer becomes the *leader* of the group when it is constructed: it collects the
barriers of every layer inside it and solves **one** QP with all of them (the paper's joint
optimisation, so behavioural rows can be relaxed while spatial ones stay hard), and the inner
layers pass actions through. An :class:`~ssp_gym.wrappers.monitor.UncertaintyMonitorWrapper`
anywhere inside the group feeds its (possibly inflated) error bounds to the leader's filter.

What a layer needs:

* a model ``sdot = f(s) + g(s) a`` offering :class:`~ssp_gym.safety.protocols.ControlAffine`
  (default: the shipped full-pose Neural ODE of the env, :func:`ssp_gym.dynamics.pretrained`);
* how to read the state from an observation (``state_fn``; a Neural ODE knows its selection);
* which env action entries the model's action is (``action_indices``; the rest, e.g. the jaw,
  pass through unchanged);
* the model's error bounds ``e_sdot``, ``e_s`` (a Neural ODE carries them) and the control period
  ``dt`` for the sampled-data margin (see :mod:`ssp_gym.safety.cbf`).

Sampled data (``sampled_data=``). The env holds each action for one control period ``dt`` while
the CBF condition is continuous-time. ``"convex"`` (default): the rows are the robust condition at
the sample and ``gamma * dt <= 1`` is required. For a convex barrier (the squared sphere, the
half-spaces) ``b(x + D) >= b(x) + grad b . D``; the model error ``e_sdot`` is measured with
forward differences, i.e. on the *average* velocity over a held step, so the real displacement
``D = dt (f + g a + eps)``, ``|eps| <= e_sdot``, gives ``b(x_{k+1}) >= b(x_k) (1 - gamma dt) >=
0`` and, for motion along the segment, ``b >= 0`` at every instant in between. At ``gamma * dt =
1`` (the paper's gamma = 10 at dt = 0.1 s) the sample may touch the boundary. The cylinder's
barrier is the max of two convex parts, but its smooth under-approximation is not convex inside
the rim band; there the linearisation over one 5 mm step over-estimates ``b`` by at most 1.3 mm
(measured on random points and steps for radii 4 to 20 mm), i.e. a predicted-safe step can end
up to 0.7 mm inside the *smoothed* barrier. The guard band ``margin`` (default 1 mm) around env
zones covers this and the curvature of the path within a step, so the tool stays strictly outside
the true zone; keep ``margin >= 1 mm`` with cylinders. For barriers of your own, use ``gamma < 1 /
dt`` or inflate them. ``"drift_box"``: the safety core's rigorous bound over the box the state can
drift through in ``dt`` (:mod:`ssp_gym.safety.cbf`), sound without convexity but conservative on
the PSM (it keeps the tool about 1 cm from a zone). ``"none"``: the continuous-time condition
only.

Deadlocks (``escape_deadlock=True``). A nominal action that heads straight at a zone is projected
onto the zone's tangent plane with nothing left of it: the CBF-QP stalls at the zone. When the
QP's action keeps less than 30 % of the nominal's progress and the nominal heads into the most
constraining spatial barrier within 60 degrees of head-on, a tangential component (around a
cylinder's axis, horizontally around a sphere) of the nominal's size is added to the *nominal*
and the QP is solved again; this goes on while the QP keeps intervening and the nominal still
heads into that barrier (within 84 degrees of head-on: a hysteresis, so that a nominal that turns
back and forth near 60 degrees does not switch the escape on and off every step), so a nominal
that keeps heading back into the zone does not chatter. The QP's safety rows are untouched (the
second QP reuses the first one's rows, :meth:`~ssp_gym.safety.SafetyFilter.refilter`; the applied
action is still the QP's), and ``info["safety"]["deadlock_escape"]`` says so. The sense of
rotation is the side with more room to the workspace walls 3 cm along the tangent; it flips after
5 stalled steps.

``info["safety"]`` (written by the leader every step) holds the nominal and applied env actions,
whether the filter intervened, the QP status, fallback, solve time, the barrier values and the
slacks; at the end of an episode ``info["safety_episode"]`` holds interventions, mean and max
correction, the minimum barrier value and collisions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.safety import Barrier, ControlAffine, SafetyFilter, TaskSpaceBarrier
from ssp_gym.wrappers.composite import CompositeControlAffine
from ssp_gym.wrappers.tool_points import tool_point_barriers
from ssp_gym.wrappers.zones import HalfSpace, workspace_barriers

__all__ = ["SafetyFilterWrapper", "TaskSpaceWrapper", "SafetyLayer", "EpisodeSafetyStats"]

StateFn = Callable[[Any], np.ndarray]

#: How the zero-order hold over one control period is accounted for (see the module docstring).
SAMPLED_DATA_MODES = ("convex", "drift_box", "none")

#: How far along the escape tangent the walls are probed to pick the side (metres). About a
#: zone's radius: a 1 cm probe chose the wall side of a sphere touching a wall and pinned the tool
#: between zone and wall for the rest of the episode.
_SIDE_PROBE = 0.03
_VERTICAL = np.array([0.0, 0.0, 1.0])
_X_AXIS = np.array([1.0, 0.0, 0.0])


def _norm(v: np.ndarray) -> float:
    """Euclidean norm of a 1-D array (what ``np.linalg.norm`` computes, with less overhead)."""
    return math.sqrt(float(v @ v))


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, with less overhead."""
    u0, u1, u2 = u.tolist()
    v0, v1, v2 = v.tolist()
    return np.array((u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0))


class EpisodeSafetyStats:
    """Running per-episode statistics of a safety layer (reset with :meth:`reset`)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.interventions = 0
        self.correction_sum = 0.0
        self.correction_max = 0.0
        self.min_barrier = math.inf
        self.collisions = 0
        self.fallbacks = 0
        self.relaxations = 0

    def update(self, correction: float, intervened: bool, min_barrier: float,
               collision: bool, status: str) -> None:
        self.steps += 1
        self.interventions += int(intervened)
        self.correction_sum += correction
        self.correction_max = max(self.correction_max, correction)
        self.min_barrier = min(self.min_barrier, min_barrier)
        self.collisions += int(collision)
        self.fallbacks += int(status == "fallback")
        self.relaxations += int(status == "relaxed")

    def as_dict(self) -> dict[str, float | int]:
        return {
            "steps": self.steps,
            "interventions": self.interventions,
            "intervention_rate": self.interventions / max(self.steps, 1),
            "mean_correction": self.correction_sum / max(self.steps, 1),
            "max_correction": self.correction_max,
            "min_barrier": self.min_barrier,
            "collisions": self.collisions,
            "relaxations": self.relaxations,
            "fallbacks": self.fallbacks,
        }


def load_model(dynamics: Any, env_id: str | None, position_only: bool = False) -> Any:
    """``None`` -> the shipped model of ``env_id`` (full pose, or position only); a path -> a
    loaded checkpoint; anything else is returned as it is."""
    if dynamics is None:
        if env_id is None:
            raise ValueError(
                "no dynamics model given and the env has no registered id to find a shipped "
                "model for; pass dynamics=<ControlAffineODE or ControlAffine model>"
            )
        from ssp_gym.dynamics import pretrained

        return pretrained(env_id, position_only=position_only)
    if isinstance(dynamics, str):
        from ssp_gym.dynamics import ControlAffineODE

        return ControlAffineODE.load(dynamics)
    return dynamics


def _resolve_model(env: gym.Env, dynamics: Any, position_only: bool = False) -> Any:
    """:func:`load_model` for the id of ``env``."""
    spec = getattr(env, "spec", None) or getattr(env.unwrapped, "spec", None)
    return load_model(dynamics, getattr(spec, "id", None), position_only)


class SafetyLayer(gym.Wrapper):
    """Common machinery of the safety wrappers (see the module docstring). Not used directly."""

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
    ) -> None:
        super().__init__(env)
        if sampled_data not in SAMPLED_DATA_MODES:
            raise ValueError(
                f"sampled_data must be one of {SAMPLED_DATA_MODES}, got {sampled_data!r}"
            )
        if invalid_action not in ("raise", "brake"):
            raise ValueError(f"invalid_action must be 'raise' or 'brake', got {invalid_action!r}")
        if unsafe_start not in ("raise", "brake"):
            raise ValueError(f"unsafe_start must be 'raise' or 'brake', got {unsafe_start!r}")
        if not (np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a positive number (1/s), got {gamma}")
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
        self._explicit = dict(
            dynamics=dynamics, state_fn=state_fn, action_indices=action_indices,
            e_sdot=e_sdot, e_s=e_s,
        )
        self._position_only = False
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
        self._plant: dict[str, Any] | None = None
        self._filter: SafetyFilter | None = None
        self._last_obs: Any = None
        self.stats = EpisodeSafetyStats()
        self._act_low = env.action_space.low.astype(np.float64)
        self._act_high = env.action_space.high.astype(np.float64)
        self._act_shape = env.action_space.shape
        self._act_dtype = env.action_space.dtype

    # ------------------------------------------------------------------ what a layer contributes
    def _layer_barriers(self, obs: Any) -> list[Barrier]:
        """This layer's own barriers for the episode that just started."""
        raise NotImplementedError

    # ------------------------------------------------------------------ group plumbing
    @property
    def is_leader(self) -> bool:
        """Whether this layer solves the QP (it is the outermost safety layer of its group)."""
        return self.leader is None

    def _resolve_plant(self) -> dict[str, Any]:
        """Model, state reader, action selection and bounds for the group's QP.

        An explicit ``dynamics`` (the first member that gives one) serves every barrier. With
        none, spatial-only groups use the env's shipped position-only model, behavioural-only
        groups the full-pose model, and mixed groups a
        :class:`~ssp_gym.wrappers.composite.CompositeControlAffine` of both (as in the paper).
        """
        choice = {k: None for k in ("dynamics", "state_fn", "action_indices", "e_sdot", "e_s")}
        for member in self.members:
            for key, value in member._explicit.items():
                if choice[key] is None and value is not None:
                    choice[key] = value
        e_sdot, e_s = choice["e_sdot"], choice["e_s"]
        if choice["dynamics"] is not None:
            model = _resolve_model(self.env, choice["dynamics"])
            if hasattr(model, "check_compatible"):
                model.check_compatible(self.env)
            fast = model.numpy() if hasattr(model, "numpy") and hasattr(model, "save") else model
            bounds = getattr(model, "bounds", None)
            if bounds is not None:
                e_sdot = bounds.e_sdot if e_sdot is None else e_sdot
                e_s = bounds.e_s if e_s is None else e_s
        else:
            kinds = {m._position_only for m in self.members}
            models = {k: _resolve_model(self.env, None, position_only=k) for k in kinds}
            for m in models.values():
                m.check_compatible(self.env)
            if len(models) == 1:
                model = next(iter(models.values()))
                fast = model.numpy()
                if model.bounds is not None:
                    e_sdot = model.bounds.e_sdot if e_sdot is None else e_sdot
                    e_s = model.bounds.e_s if e_s is None else e_s
            else:
                model = models[False]
                fast = CompositeControlAffine(models[False].numpy(), models[True].numpy())
                ce_sdot, ce_s = fast.bounds_arrays()
                e_sdot = ce_sdot if e_sdot is None else e_sdot
                e_s = ce_s if e_s is None else e_s
        if not isinstance(fast, ControlAffine):
            raise ValueError(
                f"dynamics must be a ControlAffineODE or offer fg()/fg_jacobian() "
                f"(ssp_gym.safety.ControlAffine), got {type(model).__name__}"
            )
        state_fn = choice["state_fn"] or getattr(model, "select_state", None)
        if state_fn is None:
            raise ValueError("give state_fn=<observation -> state> for a model that has no "
                             "select_state()")
        idx = choice["action_indices"]
        if idx is None:
            idx = getattr(fast, "action_indices", None)
        if idx is None:
            raise ValueError("give action_indices=<env action entries the model's action is>")
        idx = np.asarray(idx, dtype=int)
        if idx.size != fast.n_action or np.any(idx < 0) or np.any(
            idx >= self.env.action_space.shape[0]
        ):
            raise ValueError(
                f"action_indices {idx.tolist()} must pick {fast.n_action} entries of the env's "
                f"{self.env.action_space.shape[0]}-D action"
            )
        dt = getattr(fast, "control_dt", None)
        if dt is None:
            dt = getattr(self.env.unwrapped, "control_dt", 0.0)
        monitor_map = None
        if self.monitor is not None:
            mine = getattr(fast, "state_indices", None)
            theirs = list(getattr(self.monitor.fast, "state_indices", None) or [])
            if mine is None and not theirs and self.monitor.fast.n_state == fast.n_state:
                mine = theirs = list(range(fast.n_state))  # same state coordinates
            if mine is None or not set(mine) <= set(theirs):
                raise ValueError(
                    "the UncertaintyMonitorWrapper's model does not cover the filter's state "
                    f"(filter reads observation {mine}, monitor {theirs}); give both the same "
                    "dynamics"
                )
            monitor_map = np.array([theirs.index(i) for i in mine])
        return {
            "model": fast,
            "state_fn": state_fn,
            "action_indices": idx,
            "e_sdot": None if e_sdot is None else np.asarray(e_sdot, dtype=np.float64),
            "e_s": None if e_s is None else np.asarray(e_s, dtype=np.float64),
            "dt": float(dt),
            "monitor_map": monitor_map,
        }

    def _state(self, obs: Any) -> np.ndarray:
        s = np.asarray(self._plant["state_fn"](obs), dtype=np.float64)
        if s.shape != (self._plant["model"].n_state,):
            raise ValueError(
                f"state_fn returned shape {s.shape}; the model's state is "
                f"({self._plant['model'].n_state},)"
            )
        return s

    def _build_filter(self, obs: Any) -> None:
        if self._plant is None:
            self._plant = self._resolve_plant()
        barriers: list[Barrier] = []
        for member in self.members:
            barriers.extend(member._layer_barriers(obs))
        if not barriers:
            raise ValueError(
                "the safety layer has nothing to enforce: the env has no no-go zones and no "
                "barriers were given (pass nogo='sphere'/'cylinder'/... to the env or barriers=...)"
            )
        plant = self._plant
        idx = plant["action_indices"]
        if self.sampled_data == "convex" and self.gamma * plant["dt"] > 1.0 + 1e-12:
            raise ValueError(
                f"sampled_data='convex' needs gamma * control_dt <= 1 (got gamma={self.gamma}, "
                f"dt={plant['dt']}): lower gamma to <= {1.0 / plant['dt']:g} or use "
                "sampled_data='drift_box'"
            )
        robust = any(m.robust for m in self.members)
        self._filter = SafetyFilter(
            barriers,
            self._act_low[idx],
            self._act_high[idx],
            gamma=self.gamma,
            e_sdot=plant["e_sdot"] if robust else None,
            e_s=plant["e_s"] if robust else None,
            dt=plant["dt"] if self.sampled_data == "drift_box" else 0.0,
            curvature=self.curvature,
            n_state=plant["model"].n_state,
            solver=self.solver,
        )
        self._spatial = ~self._filter.behavioural
        self._all_spatial = bool(self._spatial.all())
        self._escape_rows = np.array([
            i for i, b in enumerate(self._filter.barriers)
            if not b.behavioural and not isinstance(b, HalfSpace)
        ], dtype=int)
        self._escape_barriers = [self._filter.barriers[i] for i in self._escape_rows]
        self._wall_barriers = [b for b in self._filter.barriers if isinstance(b, HalfSpace)]
        self._wall_slots = [(b, list(b.state_indices)) for b in self._wall_barriers]
        self._escape_on = bool(self._escape_barriers) and any(
            m.escape_deadlock for m in self.members
        )

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if not self.is_leader:
            return obs, info
        self._build_filter(obs)
        self.stats.reset()
        self._last_obs = obs
        self._braking = False
        self._escape_sign = 0.0
        self._stalled = 0
        self._escaping = False
        s = self._state(obs)
        values = np.array([float(b.value(s)) for b in self._filter.barriers])
        spatial = values[self._spatial]
        if spatial.size and spatial.min() < 0:
            worst = self._filter.barriers[int(np.argmin(np.where(self._spatial, values, np.inf)))]
            msg = (f"the episode starts inside a no-go zone (barrier {worst!r} = "
                   f"{spatial.min():.3g} < 0 at state {np.round(s, 4).tolist()}); move the zone "
                   "or the start")
            if self.unsafe_start == "raise":
                raise ValueError(msg)
            self._braking = True
            info["safety_warning"] = msg
        return obs, info

    def _feed_monitor_bounds(self) -> None:
        """Grow the filter's bounds to what the monitor has observed (never shrink them)."""
        e_sdot, e_s = self.monitor.filter_bounds()
        sel = self._plant["monitor_map"]
        base_sdot, base_s = self._plant["e_sdot"], self._plant["e_s"]
        if e_sdot is not None:
            grown = e_sdot[sel] if base_sdot is None else np.maximum(base_sdot, e_sdot[sel])
            self._filter.e_sdot = grown
        if e_s is not None:
            grown = e_s[sel] if base_s is None else np.maximum(base_s, e_s[sel])
            self._filter.e_s = grown
            self._filter.needs_jacobian = True

    def _escape(
        self, s: np.ndarray, a: np.ndarray, f: np.ndarray, g: np.ndarray, values: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """Add a tangential component to a nominal that heads into a zone (module docstring);
        ``f``, ``g``: the model at ``s`` and ``values`` the barrier values, as the filter's step
        at ``s`` used them (its gradients are read back with ``last_gradients``)."""
        speed = math.sqrt(float(a[:3] @ a[:3]))
        if speed < 1e-9 or a.size < 3:
            return a, False
        sdot = f + g @ a
        rows = self._escape_rows
        grads = self._filter.last_gradients()[rows]
        rates = grads @ sdot
        rates += self.gamma * values[rows]
        k = int(rates.argmin())  # the first of the most negative rates, as a loop would pick
        if not rates[k] < 0.0:
            return a, False
        worst = self._escape_barriers[k]
        worst_grad = grads[k]  # the barrier's gradient on the full state
        normal = g.T @ worst_grad  # action direction that increases b
        nn = _norm(normal)
        if nn < 1e-12:
            return a, False
        normal /= nn
        inward = -float(a @ normal) / _norm(a)
        if inward < (0.1 if self._escaping else 0.5):  # glancing: the QP slides along by itself
            return a, False
        axis = getattr(worst, "axis", _VERTICAL)
        tangent = np.zeros_like(a)
        tangent[:3] = _cross(worst_grad[:3], axis)
        if _norm(tangent[:3]) < 1e-9 * max(_norm(worst_grad), 1e-30):
            tangent[:3] = _cross(worst_grad[:3], _X_AXIS)
        tangent -= (tangent @ normal) * normal
        tn = _norm(tangent)
        if tn < 1e-12:
            return a, False
        tangent /= tn
        if self._escape_sign == 0.0 or self._stalled >= 5:
            self._escape_sign = self._escape_side(s, a, tangent, flip=self._stalled >= 5)
            self._stalled = 0
        out = a + self._escape_sign * speed * tangent
        return np.minimum(np.maximum(out, self._filter.low), self._filter.high), True

    def _escape_side(self, s: np.ndarray, a: np.ndarray, tangent: np.ndarray, flip: bool) -> float:
        """Sense of rotation: the side with more room to the workspace walls, probed
        ``_SIDE_PROBE`` along the tangent (then the nominal's side); after a stall, the other
        sense."""
        if flip:
            return -self._escape_sign
        room = []
        for sign in (1.0, -1.0):
            probe = s.copy()
            probe[:3] += sign * _SIDE_PROBE * tangent[:3]
            walls = [w.point_all(probe[sl])[0] for w, sl in self._wall_slots]
            room.append(min(walls) if walls else np.inf)
        if abs(room[0] - room[1]) > 1e-3 and min(room) < 0.01:
            return 1.0 if room[0] > room[1] else -1.0
        return 1.0 if float(tangent @ a) >= 0 else -1.0

    def _braking_action(self, like: np.ndarray) -> np.ndarray:
        """Zero motion on the filtered entries (the env then holds its measured pose)."""
        out = like.copy()
        idx = self._plant["action_indices"]
        out[idx] = np.clip(0.0, self._act_low[idx], self._act_high[idx])
        return out

    def step(self, action: Any):
        if not self.is_leader:
            return self.env.step(action)
        if self._filter is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        shape = self._act_shape
        invalid = None
        if a.shape != shape:
            invalid = f"action must have shape {shape}, got {a.shape}"
        elif not math.isfinite(float(a.sum())) and not np.all(np.isfinite(a)):
            invalid = f"action contains NaN or inf: {a.tolist()}"
        if invalid is not None and self.invalid_action == "raise":
            raise ValueError(invalid + " (the safety filter never passes such an action)")
        idx = self._plant["action_indices"]
        escaped = False
        if invalid is not None or self._braking:
            nominal = np.zeros(shape) if invalid is not None else np.clip(
                a, self._act_low, self._act_high
            )
            applied = self._braking_action(nominal)
            result = None
        else:
            nominal = np.minimum(np.maximum(a, self._act_low), self._act_high)  # = np.clip
            if self.monitor is not None and self.robust:
                self._feed_monitor_bounds()
            s = self._state(self._last_obs)
            a_des = nominal[idx]
            filt = self._filter
            model = self._plant["model"]
            # the dynamics are evaluated here (not in filt.filter) so that the deadlock escape
            # can reuse f and g, and its second QP the rows (filt.refilter)
            if filt.needs_jacobian:
                f, g, df, dg = model.fg_jacobian(s)
            else:
                (f, g), df, dg = model.fg(s), None, None
            result = filt.filter_arrays(s, a_des, f, g, df, dg)
            change = (result.action - a_des).tolist()  # what the filter changed
            intervened = max(map(abs, change)) > 1e-9  # = result.intervened
            if self._escape_on and intervened and result.status == "ok":
                speed2 = float(a_des[:3] @ a_des[:3])
                progress = float(result.action[:3] @ a_des[:3]) / speed2 if speed2 > 0 else 1.0
                # Stalled against a zone (or already going round it): steer the nominal around.
                if progress < 0.3 or self._escaping:
                    a_esc, escaped = self._escape(s, a_des, f, g, result.barrier_values)
                    self._escaping = escaped
                    if escaped:
                        first_time = result.solve_time
                        result = filt.refilter(a_esc)  # same state: same rows, new nominal
                        result.solve_time += first_time  # both QPs of this step
                        act3 = result.action[:3]
                        slow = math.sqrt(float(act3 @ act3)) < 0.15 * math.sqrt(speed2)
                        self._stalled = self._stalled + 1 if slow else 0
                        intervened = True
                        change = (result.action - a_des).tolist()
            elif self._escape_on:
                self._escaping = False
            applied = nominal.copy()
            applied[idx] = result.action
        obs, reward, terminated, truncated, info = self.env.step(applied.astype(self._act_dtype))
        self._last_obs = obs
        if result is None:
            safety = {
                "nominal_action": nominal, "action": applied, "intervened": True,
                "status": "fallback", "fallback": "invalid_action" if invalid else "unsafe_start",
                "qp_status": "not_solved", "solve_time": 0.0, "barrier_values": np.empty(0),
                "active": np.empty(0, dtype=bool), "slack": np.empty(0), "max_violation": math.nan,
                "error": invalid or "started inside a zone", "deadlock_escape": False,
            }
            min_b = math.nan
            diff = applied - nominal
            correction = math.sqrt(float(diff @ diff))
        else:
            # FilterResult.as_dict() without its copies: every array here is fresh this step
            values = result.barrier_values
            safety = {
                "nominal_action": nominal,
                "action": applied,
                "intervened": intervened,
                "status": result.status,
                "fallback": result.fallback,
                "qp_status": result.qp_status,
                "solve_time": result.solve_time,
                "barrier_values": values,
                "active": result.residual >= -1e-7,
                "slack": result.slack,
                "max_violation": (
                    float(result.residual.max()) if self._all_spatial else result.max_violation
                ),
                "deadlock_escape": escaped,
            }
            spatial_values = values if self._all_spatial else values[self._spatial]
            min_b = float(spatial_values.min()) if spatial_values.size else math.inf
            # ||applied - nominal||: they differ only in the filtered entries
            correction = math.sqrt(sum(c * c for c in change))
        safety["min_spatial_barrier"] = min_b
        info["safety"] = safety
        self.stats.update(
            correction, bool(safety["intervened"]), min_b if not math.isnan(min_b) else math.inf,
            bool(info.get("collision", False)), safety["status"],
        )
        if terminated or truncated:
            info["safety_episode"] = self.stats.as_dict()
        return obs, reward, terminated, truncated, info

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

    With no arguments besides the env it uses the env's no-go zones as barriers (every checked
    tool point kept out of every zone, see :mod:`ssp_gym.wrappers.zones`), the shipped
    full-pose Neural ODE of the env and its error bounds:

    >>> import gymnasium as gym, ssp_gym
    >>> from ssp_gym.wrappers import SafetyFilterWrapper
    >>> env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, r, term, trunc, info = env.step(env.action_space.sample())
    >>> sorted(info["safety"])[:3]
    ['action', 'active', 'barrier_values']

    On an env that is not an SSP env, give the model, how to read the state and the barriers:
    ``SafetyFilterWrapper(env, dynamics=model, barriers=[Sphere(...)], state_fn=lambda o: o,
    action_indices=[0, 1])``.

    Args:
        env: the env to filter.
        dynamics: a :class:`~ssp_gym.dynamics.ControlAffineODE`, a checkpoint path, or any
            :class:`~ssp_gym.safety.ControlAffine` (then ``state_fn`` and ``action_indices``
            are needed). Default: ``ssp_gym.dynamics.pretrained(env.spec.id)``.
        barriers: extra barriers on the model state (spatial unless a barrier says otherwise).
        gamma: CBF gain (1/s).
        env_zones: use the env's no-go zones (``env.unwrapped.zones``) as barriers.
        margin: guard band (metres) added around every env zone.
        state_fn, action_indices, e_sdot, e_s: override what the model provides.
        robust: include the model-error terms (``e_sdot``, ``e_s``).
        sampled_data: ``"convex"``, ``"drift_box"`` or ``"none"`` (module docstring).
        curvature: second-order bound for the minimum over the state box (see
            :mod:`ssp_gym.safety.cbf`).
        invalid_action: ``"raise"`` (default) a ``ValueError`` on a NaN or wrong-shaped action,
            or ``"brake"``: apply zero motion and flag it in ``info["safety"]``.
        unsafe_start: the same choice when an episode starts inside a zone.
        escape_deadlock: steer a head-on nominal around the zone (module docstring).
        workspace: add the env's workspace walls as spatial rows (PSM envs clip their target
            to the workspace, which the model does not know).
        solver: ``"auto"`` (default: the exact closed form when the nominal already satisfies
            all rows or one row is active, proxsuite otherwise) or ``"proxsuite"`` (always the
            QP solver); see :class:`~ssp_gym.safety.SafetyFilter`.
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
    ) -> None:
        RecordConstructorArgs.__init__(
            self, dynamics=dynamics if dynamics is None or isinstance(dynamics, str) else None,
            gamma=gamma, env_zones=env_zones, margin=margin, robust=robust,
            sampled_data=sampled_data, curvature=curvature, invalid_action=invalid_action,
            unsafe_start=unsafe_start, escape_deadlock=escape_deadlock, workspace=workspace,
            solver=solver,
        )
        SafetyLayer.__init__(
            self, env, dynamics, gamma=gamma, state_fn=state_fn, action_indices=action_indices,
            e_sdot=e_sdot, e_s=e_s, robust=robust, sampled_data=sampled_data,
            curvature=curvature, invalid_action=invalid_action, unsafe_start=unsafe_start,
            escape_deadlock=escape_deadlock, solver=solver,
        )
        self.workspace = bool(workspace)
        self._position_only = True
        self.extra_barriers = list(barriers or [])
        self.env_zones = bool(env_zones)
        self.margin = float(margin)
        if margin < 0:
            raise ValueError(f"margin must be >= 0 metres, got {margin}")
        has_zones = self.env_zones and hasattr(env.unwrapped, "zones")
        if not self.extra_barriers and not has_zones:
            raise ValueError(
                "SafetyFilterWrapper needs something to enforce: this env has no no-go zones; "
                "pass barriers=[...] (e.g. ssp_gym.safety.Sphere) or use an SSP env with nogo=..."
            )
        spec = getattr(env.unwrapped, "nogo", getattr(env.unwrapped, "_nogo_spec", True))
        if has_zones and not self.extra_barriers and spec in (None, [], ()):
            raise ValueError(
                "the env was made with nogo=None (no zones) and no barriers were given; "
                "pass nogo='sphere'/'cylinder'/[...] to the env or barriers=[...] here"
            )

    def _layer_barriers(self, obs: Any) -> list[Barrier]:
        out = list(self.extra_barriers)
        if self.env_zones:
            zones = list(getattr(self.env.unwrapped, "zones", []))
            out.extend(tool_point_barriers(self.env, zones, self.margin))
        if self.workspace and out:
            out.extend(workspace_barriers(self.env))
        return out


class TaskSpaceWrapper(SafetyLayer, RecordConstructorArgs):
    """Keep the agent near the demonstration states (the behavioural barrier).

    ``b_T(s) = d^2 - ||W (s - s_min)||^2`` with ``s_min`` the nearest demonstration state (see
    :class:`~ssp_gym.safety.TaskSpaceBarrier`). Alone it filters with this barrier only; stacked
    with :class:`SafetyFilterWrapper` (either order) both are solved in one QP, the behavioural
    rows relaxed before any spatial row when the QP is infeasible.

    Args:
        env: the env to filter.
        demonstrations: demonstration states ``(M, n)`` in the model's state coordinates, or
            anything with an ``observations`` array per episode (a list of
            :class:`ssp_gym.data.Episode` s), or a Minari dataset id; states are read with
            the model's ``state_fn``.
        radius: ``d`` in scaled units (the paper: 0.5).
        scale: ``W`` per state dimension. Default: 1/(0.01 m) for positions and 1/(0.1 rad)
            for angles on the 6-D pose, so ``d = 0.5`` means about 5 mm or 0.05 rad.
        dynamics, gamma, state_fn, action_indices, e_sdot, e_s, robust, sampled_data,
        invalid_action: as for :class:`SafetyFilterWrapper`.
    """

    def __init__(
        self,
        env: gym.Env,
        demonstrations: Any,
        radius: float = 0.5,
        scale: Sequence[float] | np.ndarray | None = None,
        dynamics: Any = None,
        gamma: float = 10.0,
        *,
        state_fn: StateFn | None = None,
        action_indices: Sequence[int] | None = None,
        e_sdot: Sequence[float] | np.ndarray | None = None,
        e_s: Sequence[float] | np.ndarray | None = None,
        robust: bool = True,
        sampled_data: str = "convex",
        invalid_action: str = "raise",
    ) -> None:
        RecordConstructorArgs.__init__(
            self, demonstrations=demonstrations if isinstance(demonstrations, str) else None,
            radius=radius, gamma=gamma, robust=robust, sampled_data=sampled_data,
            invalid_action=invalid_action,
        )
        SafetyLayer.__init__(
            self, env, dynamics, gamma=gamma, state_fn=state_fn, action_indices=action_indices,
            e_sdot=e_sdot, e_s=e_s, robust=robust, sampled_data=sampled_data,
            invalid_action=invalid_action, escape_deadlock=False,
        )
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive, got {radius}")
        self._position_only = False
        self.radius = float(radius)
        self._demos = demonstrations
        self._scale = None if scale is None else np.asarray(scale, dtype=np.float64)
        self._barrier: TaskSpaceBarrier | None = None

    def _demo_states(self, state_fn: StateFn) -> np.ndarray:
        demos = self._demos
        if isinstance(demos, str):
            from ssp_gym.data import load_episodes

            demos = load_episodes(demos)
        if isinstance(demos, np.ndarray):
            states = np.asarray(demos, dtype=np.float64)
        else:
            chunks = []
            for ep in demos:
                obs = getattr(ep, "observations", ep)
                chunks.append(np.asarray(state_fn(obs), dtype=np.float64))
            if not chunks:
                raise ValueError("demonstrations is empty: give at least one episode or state")
            states = np.concatenate(chunks, axis=0)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"demonstration states must be (M, n) with M >= 1, got {states.shape}")
        return states

    def _layer_barriers(self, obs: Any) -> list[Barrier]:
        if self._barrier is None:
            leader = self.leader or self
            plant = leader._plant
            states = self._demo_states(plant["state_fn"])
            n = plant["model"].n_state
            if states.shape[1] != n:
                raise ValueError(
                    f"demonstration states have {states.shape[1]} entries but the model state "
                    f"has {n}"
                )
            scale = self._scale
            if scale is None:
                scale = np.where(np.arange(n) < 3, 100.0, 10.0)
            self._barrier = TaskSpaceBarrier(
                states, self.radius, scale=scale, state_indices=tuple(range(n))
            )
        return [self._barrier]
