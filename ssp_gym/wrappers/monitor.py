"""Online uncertainty monitoring of the dynamics model from real transitions."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.validation import (
    check_bool,
    check_index_list,
    check_real,
    check_vector,
    describe,
)
from ssp_gym.wrappers.env_info import env_control_dt, registered_env_id
from ssp_gym.wrappers.plant import resolve_plant

__all__ = ["UncertaintyMonitorWrapper"]


def _copy(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None else a.copy()


class UncertaintyMonitorWrapper(gym.Wrapper, RecordConstructorArgs):
    """Measure the model's derivative and one-step errors on every real transition.

    For each step ``(s_t, a_t, s_{t+1})`` (``a_t`` is the action the env really applied: the
    filtered one when a safety layer sits outside this wrapper, read from ``info["safety"]``)
    it computes, per state dimension,

    * the derivative error ``|(s_{t+1} - s_t) / dt - (f(s_t) + g(s_t) a_t)|`` (angles wrapped),
    * the one-step error ``|s_{t+1} - RK4(s_t, a_t)|``,

    and writes ``info["uncertainty"]`` with these errors, their running maxima (this episode, and
    ``max_*`` over the history kept: this episode, or every episode since construction with
    ``across_episodes=True``), the calibrated bounds of the model and ``exceeded`` (this step's
    error is above a calibrated bound in some dimension).

    Inside a :class:`~ssp_gym.wrappers.SafetyFilterWrapper` stack (``feed_filter=True``) the
    filter uses ``max(calibrated, inflation * running max)`` per dimension: when the model
    turns out worse than calibrated, the robust margins grow and the safe set contracts.

    Args:
        env: the env (an SSP env or any env the model fits).
        dynamics: a :class:`~ssp_gym.dynamics.ControlAffineODE` (default: the env's shipped
            model) or a checkpoint path.
        inflation: factor (``>= 1``) on the observed running maxima before they are fed to
            the filter.
        feed_filter: whether a safety layer in the same stack uses the monitored bounds.
        state_fn: observation -> model state (default: the model's selection).
        action_indices: env action entries of the model action (default: the model's).
        e_sdot, e_s: calibrated bounds for a model that carries none (default: zero).
        across_episodes: keep the running maxima (and ``exceed_count``) over every episode since
            construction. Default ``False``: they restart with each episode, so an episode (its
            infos, and the bounds fed to a filter) depends only on its seed.
    """

    def __init__(
        self,
        env: gym.Env,
        dynamics: Any = None,
        inflation: float = 1.0,
        feed_filter: bool = True,
        *,
        state_fn: Any = None,
        action_indices: Any = None,
        e_sdot: Any = None,
        e_s: Any = None,
        across_episodes: bool = False,
    ) -> None:
        RecordConstructorArgs.__init__(
            self, dynamics=dynamics if dynamics is None or isinstance(dynamics, str) else None,
            inflation=inflation, feed_filter=feed_filter, across_episodes=across_episodes,
        )
        # every argument is checked before a model is loaded
        inflation = check_real("inflation", inflation, low=1.0,
                               why="the filter must get at least the errors measured")
        feed_filter = check_bool("feed_filter", feed_filter)
        self.across_episodes = check_bool("across_episodes", across_episodes)
        if state_fn is not None and not callable(state_fn):
            raise TypeError(f"state_fn must be a function observation -> model state, got "
                            f"{describe(state_fn)}")
        if action_indices is not None:
            width = env.action_space.shape[0] if len(env.action_space.shape) == 1 else None
            action_indices = check_index_list("action_indices", action_indices, bound=width)
        if e_sdot is not None:
            e_sdot = check_vector("e_sdot", e_sdot, low=0.0)
        if e_s is not None:
            e_s = check_vector("e_s", e_s, low=0.0)
        super().__init__(env)
        self.plant = resolve_plant(
            env_id=registered_env_id(env), observation_space=env.observation_space,
            action_space=env.action_space, control_dt=env_control_dt(env), kind="full",
            dynamics=dynamics, state_fn=state_fn, action_indices=action_indices,
        )
        model = self.plant.source
        self.model = model
        self.fast = self.plant.model
        self.state_fn = self.plant.state_fn
        self.action_indices = self.plant.action_indices
        self.dt = self.plant.dt if self.plant.dt > 0 else 0.1
        bounds = getattr(model, "bounds", None)
        n = self.fast.n_state
        if e_sdot is None and bounds is not None:
            e_sdot = bounds.e_sdot
        if e_s is None and bounds is not None:
            e_s = bounds.e_s
        for name, value in (("e_sdot", e_sdot), ("e_s", e_s)):
            if value is not None and np.size(value) != n:
                raise ValueError(f"{name} must have {n} entries (one per model state "
                                 f"dimension), got {np.size(value)}")
        #: The calibrated bounds (``None``: the model has none; then nothing is "exceeded").
        self.calibrated_e_sdot = None if e_sdot is None else np.asarray(e_sdot, dtype=np.float64)
        self.calibrated_e_s = None if e_s is None else np.asarray(e_s, dtype=np.float64)
        self.inflation = float(inflation)
        self.feed_filter = bool(feed_filter)
        self.max_e_sdot = np.zeros(n)
        self.max_e_s = np.zeros(n)
        self.episode_max_e_sdot = np.zeros(n)
        self.episode_max_e_s = np.zeros(n)
        self.exceed_count = 0
        self._s: np.ndarray | None = None

    # Model helpers: a FastControlAffine has them; any other ControlAffine gets these defaults.
    def _derivative(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        if hasattr(self.fast, "derivative"):
            return self.fast.derivative(s, a)
        f, g = self.fast.fg(s)
        return f + g @ a

    def _difference(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if hasattr(self.fast, "difference"):
            return self.fast.difference(x, y)
        return x - y

    def _step(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        if hasattr(self.fast, "difference") and hasattr(self.fast, "step"):
            return self.fast.step(s, a)
        h = self.dt
        k1 = self._derivative(s, a)
        k2 = self._derivative(s + 0.5 * h * k1, a)
        k3 = self._derivative(s + 0.5 * h * k2, a)
        k4 = self._derivative(s + h * k3, a)
        return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """The wrapped goal env's vectorised ``compute_reward`` (so HER works on the stack)."""
        return self.env.get_wrapper_attr("compute_reward")(achieved_goal, desired_goal, info)

    def monitored_state(self) -> tuple[tuple[int, ...] | None, int]:
        """The observation entries the monitor's model state reads (``None``: not known) and
        its size: where a safety filter finds its own state entries in the monitored errors
        (a vector filter asks each sub-env's monitor through ``call``)."""
        idx = getattr(self.plant.model, "state_indices", None)
        return (None if idx is None else tuple(int(i) for i in idx)), int(self.plant.n_state)

    def filter_bounds(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Bounds for a safety filter: ``max(calibrated, inflation * running max)``."""
        if not self.feed_filter:
            return self.calibrated_e_sdot, self.calibrated_e_s
        e_sdot = self.inflation * self.max_e_sdot
        e_s = self.inflation * self.max_e_s
        if self.calibrated_e_sdot is not None:
            e_sdot = np.maximum(e_sdot, self.calibrated_e_sdot)
        if self.calibrated_e_s is not None:
            e_s = np.maximum(e_s, self.calibrated_e_s)
        return e_sdot, e_s

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._s = np.asarray(self.state_fn(obs), dtype=np.float64)
        self.episode_max_e_sdot[:] = 0.0
        self.episode_max_e_s[:] = 0.0
        if not self.across_episodes:
            self.max_e_sdot[:] = 0.0
            self.max_e_s[:] = 0.0
            self.exceed_count = 0
        return obs, info

    def step(self, action: Any):
        if self._s is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        applied = info.get("safety", {}).get("action", action)
        a = np.asarray(applied, dtype=np.float64)[self.action_indices]
        s0 = self._s
        s1 = np.asarray(self.state_fn(obs), dtype=np.float64)
        fd = self._difference(s1, s0) / self.dt
        e_sdot = np.abs(fd - self._derivative(s0, a))
        e_s = np.abs(self._difference(s1, self._step(s0, a)))
        np.maximum(self.max_e_sdot, e_sdot, out=self.max_e_sdot)
        np.maximum(self.max_e_s, e_s, out=self.max_e_s)
        np.maximum(self.episode_max_e_sdot, e_sdot, out=self.episode_max_e_sdot)
        np.maximum(self.episode_max_e_s, e_s, out=self.episode_max_e_s)
        exceeded = False
        if self.calibrated_e_sdot is not None:
            exceeded = bool(np.any(e_sdot > self.calibrated_e_sdot))
        if self.calibrated_e_s is not None:
            exceeded = exceeded or bool(np.any(e_s > self.calibrated_e_s))
        self.exceed_count += int(exceeded)
        e_sdot_f, e_s_f = self.filter_bounds()
        info["uncertainty"] = {
            "e_sdot": e_sdot,
            "e_s": e_s,
            "E_sdot": float(e_sdot.sum()),
            "E_s": float(e_s.sum()),
            "episode_max_e_sdot": self.episode_max_e_sdot.copy(),
            "episode_max_e_s": self.episode_max_e_s.copy(),
            "max_e_sdot": self.max_e_sdot.copy(),
            "max_e_s": self.max_e_s.copy(),
            # fresh arrays in every info (users keep infos; nothing may alias across steps)
            "calibrated_e_sdot": _copy(self.calibrated_e_sdot),
            "calibrated_e_s": _copy(self.calibrated_e_s),
            "filter_e_sdot": _copy(e_sdot_f),
            "filter_e_s": _copy(e_s_f),
            "exceeded": exceeded,
            "exceed_count": self.exceed_count,
        }
        self._s = s1
        return obs, reward, terminated, truncated, info
