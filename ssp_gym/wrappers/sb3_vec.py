"""Any Gymnasium ``VectorEnv`` as a stable-baselines3 ``VecEnv``, so SB3 trains on batched envs.

SB3 does not take a Gymnasium vector env: it has its own ``VecEnv`` interface (a list of info
dicts, one per env; autoreset inside ``step`` with the last observation of an episode in
``info["terminal_observation"]``; ``env_method`` / ``get_attr`` / ``set_attr`` with
``indices``). :class:`SB3VecEnv` translates, so that the batched safety filter
(:class:`~ssp_gym.wrappers.VectorSafetyFilter`: one QP call for all sub-envs per step) is what
SB3 steps::

    import gymnasium as gym, ssp_gym
    from gymnasium.vector import AutoresetMode
    from stable_baselines3 import PPO
    from ssp_gym.wrappers import SB3VecEnv, VectorSafetyFilter

    venv = VectorSafetyFilter(gym.make_vec(
        "SSP/NeedleReach-v0", num_envs=4, vectorization_mode="sync", nogo="sphere"))
    model = PPO("MultiInputPolicy", SB3VecEnv(venv)).learn(10_000)

Autoreset. SB3 expects a finished sub-env to be reset within the same ``step``: the step that
ends an episode returns the *new* episode's first observation, with the last one in
``info["terminal_observation"]``. Every autoreset mode of Gymnasium 1.x vector envs
(``gymnasium.vector.AutoresetMode``) is turned into that:

* ``SAME_STEP``: the vector env resets within the step itself; the last observation and info
  come in ``info["final_obs"]`` / ``info["final_info"]``.
* ``NEXT_STEP`` (the default of ``gym.make_vec``): the vector env would spend the *next* step on
  the reset, ignoring that step's action, which SB3 cannot express. This adapter resets the
  finished sub-envs at once instead, within the step that ended their episodes, with
  ``reset(options={"reset_mask": done})`` (Gymnasium 1.x's partial reset, which clears the
  vector env's pending autoreset of those sub-envs; the vector safety filter follows it), so
  the vector env never autoresets itself.
* ``DISABLED``: the same partial reset, which the vector env expects of its user.

In every mode SB3 sees the same stream: the same observations, rewards, dones and
terminal observations for the same actions and seeds.

Infos. As SB3's own vector envs, ``reset_infos[i]`` holds the info of sub-env ``i``'s last
reset. Gymnasium's dict of arrays (``info[key][i]`` valid where ``info["_" + key][i]``) becomes
one dict per sub-env, nested dicts included: ``infos[i]["safety"]["action"]`` is sub-env
``i``'s applied action, which :class:`~ssp_gym.wrappers.SafeReplayBuffer` stores. A finished
sub-env's dict is the info of its last step (not of the reset) plus ``terminal_observation``
and SB3's ``TimeLimit.truncated`` (truncated and not terminated).

HER. ``HerReplayBuffer`` recomputes rewards through ``env_method("compute_reward", ...,
indices=[i])``; that is forwarded with ``VectorEnv.call`` (which runs on every sub-env; the
results of the asked ones are returned), so HER works too.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, VectorEnv
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

__all__ = ["SB3VecEnv", "split_vector_info"]


def split_vector_info(info: dict[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """Gymnasium's vector info (arrays over sub-envs, ``"_key"`` masks) as one dict per
    sub-env. Nested dicts are split the same way; an entry without a mask is given to every
    sub-env; a value that is not a sequence of ``num_envs`` items is given whole to each."""
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    for key, value in info.items():
        if key.startswith("_") and key[1:] in info:
            continue  # a mask
        mask = info.get(f"_{key}")
        if isinstance(value, dict):
            parts = split_vector_info(value, num_envs)
        elif (isinstance(value, (np.ndarray, list, tuple)) and len(value) == num_envs
              and not (isinstance(value, np.ndarray) and value.ndim == 0)):
            parts = list(value)
        else:
            parts = [value] * num_envs
        for i in range(num_envs):
            if mask is None or bool(mask[i]):
                out[i][key] = parts[i]
    return out


def _obs_row(obs: Any, i: int) -> Any:
    """Sub-env ``i``'s observation of a batched (dict) observation, copied."""
    if isinstance(obs, dict):
        return {k: np.array(v[i], copy=True) for k, v in obs.items()}
    return np.array(obs[i], copy=True)


class SB3VecEnv(VecEnv):
    """A Gymnasium ``VectorEnv`` (sync, async, or a vector wrapper such as
    :class:`~ssp_gym.wrappers.VectorSafetyFilter`) behind SB3's ``VecEnv`` interface.

    See the module docstring for autoreset, infos and HER.

    Args:
        venv: the vector env, in any autoreset mode (``NEXT_STEP``, ``SAME_STEP``,
            ``DISABLED``; read from ``venv.metadata["autoreset_mode"]``, ``NEXT_STEP`` when
            absent, as Gymnasium defaults).

    Raises:
        TypeError: ``venv`` is not a Gymnasium ``VectorEnv``.
        ValueError: an autoreset mode this adapter does not know, or Gymnasium's
            ``AsyncVectorEnv`` with ``shared_memory=False`` in ``NEXT_STEP`` mode (its workers
            keep their pending autoreset through a partial reset, so the next step would reset
            the new episode again).
    """

    def __init__(self, venv: VectorEnv) -> None:
        if not isinstance(venv, VectorEnv):
            raise TypeError(f"venv must be a gymnasium.vector.VectorEnv, got {type(venv)!r}; "
                            "for a single env SB3 takes it directly")
        mode = venv.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        try:
            mode = AutoresetMode(mode)
        except ValueError:
            raise ValueError(f"venv.metadata['autoreset_mode'] is {mode!r}, not one of "
                             f"{[m.value for m in AutoresetMode]}") from None
        if mode == AutoresetMode.NEXT_STEP and isinstance(venv.unwrapped, AsyncVectorEnv) \
                and not venv.unwrapped.shared_memory:
            raise ValueError(
                "an AsyncVectorEnv with shared_memory=False in NEXT_STEP autoreset mode keeps "
                "each worker's pending autoreset through reset(options={'reset_mask': ...}), "
                "so the step after an in-step reset would reset the new episode again: make it "
                "with shared_memory=True (the default) or vector_kwargs={'autoreset_mode': "
                "gymnasium.vector.AutoresetMode.SAME_STEP}")
        self.venv = venv
        self.autoreset_mode = mode
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space,
                         venv.single_action_space)

    # ------------------------------------------------------------------ stepping
    def reset(self) -> VecEnvObs:
        """Reset every sub-env (with the seeds / options set by ``seed`` / ``set_options``)."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._options[0] if self._options and self._options[0] else None
        obs, info = self.venv.reset(seed=seeds, options=options)
        self.reset_infos = split_vector_info(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the actions of the next :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every sub-env; finished ones are reset within the step (see the module
        docstring)."""
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        infos = split_vector_info(info, self.num_envs)
        if dones.any():
            if self.autoreset_mode == AutoresetMode.SAME_STEP:
                finals = split_vector_info(info.get("final_info", {}), self.num_envs)
                final_obs = info.get("final_obs")
                for i in np.flatnonzero(dones):
                    infos[i].pop("final_info", None)
                    infos[i].pop("final_obs", None)
                    # the reset's info (with what vector wrappers added for the step)
                    self.reset_infos[i] = dict(infos[i])
                    infos[i].update(finals[i])  # the last step's info over the reset's
                    infos[i]["terminal_observation"] = final_obs[i]
            else:  # NEXT_STEP, DISABLED: reset the finished sub-envs here, now
                for i in np.flatnonzero(dones):
                    infos[i]["terminal_observation"] = _obs_row(obs, i)
                # (a fresh dict each time: the vector env pops the mask from it)
                obs, reset_info = self.venv.reset(options={"reset_mask": dones.copy()})
                reset_infos = split_vector_info(reset_info, self.num_envs)
                for i in np.flatnonzero(dones):
                    self.reset_infos[i] = reset_infos[i]
            for i in np.flatnonzero(dones):
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, np.asarray(reward, dtype=np.float32), dones, infos

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()

    # ------------------------------------------------------------------ sub-env access
    def _indices(self, indices: VecEnvIndices) -> list[int]:
        return list(self._get_indices(indices))

    def _vector_method(self, name: str) -> Any:
        """``venv.<name>`` (``get_attr``, ``set_attr``, ``call``) from the outermost vector
        wrapper that has it: not every ``VectorWrapper`` forwards them (Gymnasium's
        ``RecordEpisodeStatistics`` does not), and they act on the sub-envs anyway."""
        v: Any = self.venv
        while not hasattr(v, name) and hasattr(v, "env"):
            v = v.env
        return getattr(v, name)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attribute ``attr_name`` of the asked sub-envs (``VectorEnv.get_attr``)."""
        values = self._vector_method("get_attr")(attr_name)
        return [values[i] for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` to ``value`` on the asked sub-envs (the others keep theirs)."""
        chosen = self._indices(indices)
        set_attr = self._vector_method("set_attr")
        if len(chosen) == self.num_envs:
            set_attr(attr_name, value)
            return
        values = list(self._vector_method("get_attr")(attr_name))
        for i in chosen:
            values[i] = value
        set_attr(attr_name, values)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call ``method_name`` on the sub-envs (``VectorEnv.call``, which runs on all of
        them) and return the results of the asked ones."""
        results = self._vector_method("call")(method_name, *method_args, **method_kwargs)
        return [results[i] for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """Whether each asked sub-env is wrapped in ``wrapper_class`` (read through
        ``VectorEnv.call`` of a helper when the vector env holds its sub-envs in this process,
        else ``False``)."""
        envs: Sequence[Any] | None = getattr(self.venv.unwrapped, "envs", None)
        chosen = self._indices(indices)
        if envs is None:
            return [False] * len(chosen)
        return [is_wrapped(envs[i], wrapper_class) for i in chosen]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per sub-env (``VectorEnv.render`` in ``rgb_array`` mode)."""
        frames: Iterable[Any] | None = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs
