"""Training stable-baselines3 agents under the safety filter.

The filtered env is an ordinary Gymnasium env, so SAC, TD3, DDPG (with or without
``HerReplayBuffer``) and PPO train on it unchanged; a filtered *vector* env
(:class:`~ssp_gym.wrappers.VectorSafetyFilter`) reaches SB3 through
:class:`~ssp_gym.wrappers.sb3_vec.SB3VecEnv`. Three pieces make that training well-founded and
visible:

* :class:`SafeReplayBuffer` (SAC, TD3, DDPG) and :class:`SafeHerReplayBuffer` (the same with
  HER): replay buffers that store the policy's own *nominal* action (default,
  :data:`DEFAULT_STORE`) or the action the filter *applied* (``store="applied"``), with the
  count of transitions the filter corrected. HER relabelling is untouched: it rewrites goals
  and rewards, never actions. DEX's buffer makes the same choice with the same default
  (:class:`ssp_gym.policies.dex_buffer.AppliedActionMixin`).
* :class:`SafetyLoggerCallback`: logs interventions, corrections, the minimum margin to the
  zones and collisions to SB3's logger (TensorBoard, CSV, stdout).

Why the nominal action is the default. An off-policy critic learns ``Q(s, a)`` from stored
transitions ``(s, a, s')``. Storing the *nominal* action treats the filter as part of the
environment: ``(s, a_nominal, s')`` is Markov (the filter is a function of the state and the
nominal), and the critic is fitted on exactly the actions the actor proposes. Storing the
*applied* one keeps each transition true to the plant's dynamics, but near a wall or a zone the
filter maps a whole region of nominal actions onto a few applied ones, so the critic never sees
the nominal actions the actor proposes there and extrapolates to them; an actor that maximises
that extrapolation can settle on pushing into a wall. Measured: SAC+HER trained 20k steps under
the filter on NeedleReach with its cylinder reached the goal in 0.00 of 20 held-out episodes
storing the applied action (it pressed into a workspace corner) and 0.95 storing the nominal
one (docs/performance.md). ``store="applied"`` keeps the other choice available, to study it.
SB3's plain ``ReplayBuffer`` / ``HerReplayBuffer`` store the nominal action too.

What PPO does instead. PPO is on-policy: its loss uses the probability of the stored action
under the policy that sampled it. That has to be the *nominal* sample (the applied action may
have almost no probability under the policy), so PPO's rollout buffer keeps the nominal action
and PPO treats the filter as part of the environment: it learns the policy whose requests,
once filtered, do well. Nothing needs changing for PPO.

>>> import gymnasium as gym, ssp_gym
>>> from stable_baselines3 import SAC
>>> from ssp_gym.wrappers import SafetyFilterWrapper
>>> from ssp_gym.wrappers.sb3 import SafeHerReplayBuffer, SafetyLoggerCallback
>>> env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"))
>>> model = SAC("MultiInputPolicy", env, learning_starts=100, buffer_size=1000, batch_size=32,
...             policy_kwargs={"net_arch": [16, 16]}, replay_buffer_class=SafeHerReplayBuffer,
...             replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"})
>>> model = model.learn(110, callback=SafetyLoggerCallback())
>>> model.replay_buffer.store
'nominal'
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.her import HerReplayBuffer

__all__ = [
    "DEFAULT_STORE",
    "STORE_MODES",
    "SafeDictReplayBuffer",
    "SafeHerReplayBuffer",
    "SafeReplayBuffer",
    "SafetyLoggerCallback",
]

#: What :class:`SafeReplayBuffer` and :class:`SafeHerReplayBuffer` store as a transition's
#: action.
STORE_MODES = ("applied", "nominal")
#: The default of every buffer that chooses (these and DEX's; the module docstring says why).
DEFAULT_STORE = "nominal"


def to_policy_scale(env_action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """An env action in the box ``[low, high]`` in SB3's ``[-1, 1]`` policy scale."""
    a = np.asarray(env_action, dtype=np.float64)
    return 2.0 * (a - low) / (high - low) - 1.0


class _StoreAppliedAction:
    """The shared part of :class:`SafeReplayBuffer` and :class:`SafeHerReplayBuffer`: before
    SB3's ``add``, replace each env's action by ``info["safety"]["action"]`` (in the policy's
    ``[-1, 1]`` scale) when ``store == "applied"``, and count the corrected transitions."""

    store: str
    n_corrected: int
    n_envs: int
    action_space: spaces.Space

    def _setup_store(self, store: str) -> None:
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"{type(self).__name__} needs a Box action space, got "
                             f"{self.action_space}")
        self.store = store
        self._low = self.action_space.low.astype(np.float64)
        self._high = self.action_space.high.astype(np.float64)
        #: how many stored transitions had an applied action different from the nominal one
        self.n_corrected = 0

    def to_policy_scale(self, env_action: np.ndarray) -> np.ndarray:
        """An env action (in the action box) in SB3's ``[-1, 1]`` policy scale."""
        return to_policy_scale(env_action, self._low, self._high)

    def _stored_action(self, action: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        for info in infos:
            safety = info.get("safety")
            if safety is not None and bool(safety.get("intervened", False)):
                self.n_corrected += 1
        if self.store != "applied":
            return action
        action = np.array(action, dtype=np.float64, copy=True).reshape((self.n_envs, -1))
        for i, info in enumerate(infos):
            safety = info.get("safety")
            if safety is None:
                raise KeyError(
                    f"{type(self).__name__}(store='applied') needs info['safety'] from a "
                    "safety filter on every step; wrap the env in SafetyFilterWrapper (or "
                    "the vector env in VectorSafetyFilter) or use store='nominal'"
                )
            action[i] = self.to_policy_scale(safety["action"])
        return action


def _check_store(store: str) -> None:
    if store not in STORE_MODES:
        raise ValueError(f"store must be one of {STORE_MODES}, got {store!r}")


class SafeReplayBuffer(_StoreAppliedAction, ReplayBuffer):
    """SB3 ``ReplayBuffer`` (SAC, TD3, DDPG without HER) that can store the filter's applied
    action.

    Every transition that reaches :meth:`add` comes from a filtered step, whose
    ``info["safety"]`` holds the ``nominal_action`` (what the policy asked for) and the applied
    ``action`` (what the env executed). SB3 hands the buffer the policy's action in its
    ``[-1, 1]`` scale; ``store="nominal"`` (default) keeps it, as SB3 does, and counts the
    transitions the filter corrected; with ``store="applied"`` it is replaced by the applied
    action, rescaled from the env's action box to that scale. See the module docstring for why
    the nominal action is the default.

    Works with a single filtered env and with
    :class:`~ssp_gym.wrappers.sb3_vec.SB3VecEnv` over a
    :class:`~ssp_gym.wrappers.VectorSafetyFilter` (one info dict per sub-env). With a
    ``Dict`` observation space (every SSP env) it builds a :class:`SafeDictReplayBuffer`, as
    SB3 picks ``DictReplayBuffer`` over ``ReplayBuffer`` itself.

    >>> import gymnasium as gym, ssp_gym
    >>> from stable_baselines3 import TD3
    >>> from ssp_gym.wrappers import SafeReplayBuffer, SafetyFilterWrapper
    >>> env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"))
    >>> model = TD3("MultiInputPolicy", env, learning_starts=50, buffer_size=500,
    ...             policy_kwargs={"net_arch": [16]}, replay_buffer_class=SafeReplayBuffer)
    >>> model = model.learn(60)
    >>> model.replay_buffer.store
    'nominal'

    Args:
        *args: as for ``ReplayBuffer`` (SB3 passes them).
        store: ``"applied"`` or ``"nominal"``.
        **kwargs: as for ``ReplayBuffer`` (``optimize_memory_usage``,
            ``handle_timeout_termination``, ...).

    Raises:
        KeyError: in :meth:`add`, with ``store="applied"``, if a step's info has no
            ``"safety"`` entry (the env is not filtered): the buffer never guesses the action.
    """

    def __new__(cls, buffer_size: int = 0, observation_space: Any = None, *args: Any,
                **kwargs: Any) -> SafeReplayBuffer:
        if cls is SafeReplayBuffer and isinstance(observation_space, spaces.Dict):
            cls = SafeDictReplayBuffer
        return super().__new__(cls)

    def __init__(self, *args: Any, store: str = DEFAULT_STORE, **kwargs: Any) -> None:
        _check_store(store)
        super().__init__(*args, **kwargs)
        self._setup_store(store)

    def add(  # type: ignore[override]
        self,
        obs: Any,
        next_obs: Any,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one transition per env, with the action chosen by ``store``."""
        super().add(obs, next_obs, self._stored_action(action, infos), reward, done, infos)


class SafeDictReplayBuffer(SafeReplayBuffer, DictReplayBuffer):
    """:class:`SafeReplayBuffer` for ``Dict`` observation spaces (SB3's ``DictReplayBuffer``);
    ``SafeReplayBuffer(...)`` returns one by itself when the observations are a ``Dict``."""


class SafeHerReplayBuffer(_StoreAppliedAction, HerReplayBuffer):
    """``HerReplayBuffer`` that stores the policy's own action (or the filter's applied one).

    As :class:`SafeReplayBuffer`, for goal-conditioned training with hindsight relabelling:
    ``store="nominal"`` (default) keeps SB3's behaviour and counts the corrected transitions;
    ``store="applied"`` replaces the policy's action by ``info["safety"]["action"]`` (rescaled
    to SB3's ``[-1, 1]`` policy scale).
    HER relabelling only rewrites goals and rewards of stored transitions, so it works the same
    with either choice.

    The applied action is read in the action space of the outermost safety wrapper; keep
    action-rescaling wrappers *inside* the filter (as the agent's action space must then be the
    filter's), or the rescaling here would be of the wrong box.

    Args:
        *args: as for ``HerReplayBuffer`` (SB3 passes them).
        store: ``"applied"`` or ``"nominal"``.
        **kwargs: as for ``HerReplayBuffer`` (``n_sampled_goal``, ``goal_selection_strategy``,
            ``copy_info_dict``, ...).

    Raises:
        KeyError: in :meth:`add`, with ``store="applied"``, if a step's info has no
            ``"safety"`` entry (the env is not filtered): the buffer never guesses the action.
    """

    def __init__(self, *args: Any, store: str = DEFAULT_STORE, **kwargs: Any) -> None:
        _check_store(store)
        super().__init__(*args, **kwargs)
        self._setup_store(store)

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one transition per env, with the action chosen by ``store``."""
        super().add(obs, next_obs, self._stored_action(action, infos), reward, done, infos)


class SafetyLoggerCallback(BaseCallback):
    """Log what the safety filter does during SB3 training.

    Keys (under ``prefix``, default ``"safety"``), written whenever SB3 dumps its logs:

    * ``intervention_rate``, ``mean_correction`` (``||applied - nominal||``), ``solve_time_ms``:
      means over the steps since the last dump;
    * ``max_correction``, ``min_safe_margin`` (``info["safe_margin"]``, metres, negative
      inside a zone), ``min_barrier`` (the filter's smallest spatial barrier value): extremes
      since the last dump;
    * ``collisions``, ``interventions``: totals since the start of training;
    * ``ep_interventions``, ``ep_mean_correction``, ``ep_max_correction``, ``ep_min_barrier``,
      ``ep_collisions``: means over the episodes that ended since the last dump (from
      ``info["safety_episode"]``).

    Steps without ``info["safety"]`` (an unfiltered env) are skipped.

    Args:
        prefix: the logger key prefix.
        dump_on_end: dump the logger once more when training ends, so the last values are
            written even if SB3's own log interval did not come round.
        verbose: SB3 verbosity.
    """

    def __init__(self, prefix: str = "safety", dump_on_end: bool = True, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.prefix = prefix
        self.dump_on_end = dump_on_end
        self.total_interventions = 0
        self.total_collisions = 0
        self._reset_window()

    def _key(self, name: str) -> str:
        return f"{self.prefix}/{name}"

    def _reset_window(self) -> None:
        self._max_correction = 0.0
        self._min_margin = math.inf
        self._min_barrier = math.inf

    def _on_step(self) -> bool:
        # SB3's logger clears its values at each dump: then a new window starts
        if self._key("max_correction") not in self.logger.name_to_value:
            self._reset_window()
        infos = self.locals.get("infos") or []
        seen = False
        for info in infos:
            safety = info.get("safety")
            if safety is None:
                continue
            seen = True
            applied = np.asarray(safety["action"], dtype=np.float64)
            nominal = np.asarray(safety["nominal_action"], dtype=np.float64)
            correction = float(np.linalg.norm(applied - nominal))
            intervened = bool(safety.get("intervened", correction > 1e-9))
            self.total_interventions += int(intervened)
            self.total_collisions += int(bool(info.get("collision", False)))
            self._max_correction = max(self._max_correction, correction)
            margin = info.get("safe_margin")
            if margin is not None and np.isfinite(margin):
                self._min_margin = min(self._min_margin, float(margin))
            min_b = safety.get("min_spatial_barrier")
            if min_b is not None and np.isfinite(min_b):
                self._min_barrier = min(self._min_barrier, float(min_b))
            self.logger.record_mean(self._key("intervention_rate"), float(intervened))
            self.logger.record_mean(self._key("mean_correction"), correction)
            self.logger.record_mean(self._key("solve_time_ms"),
                                    1e3 * float(safety.get("solve_time", 0.0)))
            episode = info.get("safety_episode")
            if episode is not None:
                for name in ("interventions", "mean_correction", "max_correction",
                             "min_barrier", "collisions"):
                    value = float(episode.get(name, math.nan))
                    if np.isfinite(value):
                        self.logger.record_mean(self._key(f"ep_{name}"), value)
        if seen:
            self.logger.record(self._key("max_correction"), self._max_correction)
            if np.isfinite(self._min_margin):
                self.logger.record(self._key("min_safe_margin"), self._min_margin)
            if np.isfinite(self._min_barrier):
                self.logger.record(self._key("min_barrier"), self._min_barrier)
            self.logger.record(self._key("interventions"), self.total_interventions)
            self.logger.record(self._key("collisions"), self.total_collisions)
        return True

    def _on_training_end(self) -> None:
        if self.dump_on_end and self._key("max_correction") in self.logger.name_to_value:
            self.logger.dump(self.num_timesteps)
