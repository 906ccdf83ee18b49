"""Run the same filtered episodes through either shell of the filter core.

``Shells("env", make, n)`` filters ``n`` envs each with its own
:class:`~ssp_gym.wrappers.SafetyFilterWrapper` (stepped one after the other);
``Shells("vector", make, n)`` filters the same ``n`` envs inside a ``SyncVectorEnv`` with one
:class:`~ssp_gym.wrappers.VectorSafetyFilter` (``SAME_STEP`` autoreset, so an episode's last
step is reported as the per-env wrapper reports it). Either way :meth:`Shells.step` returns
per-env observations and infos (the vector infos split per sub-env, an ended episode's own
``final_obs`` / ``final_info``), so a safety test reads ``infos[i]["collision"]`` and
``infos[i]["safety"]["status"]`` alike for both. Sub-env ``i`` is reset with ``seed + i``, as
``SyncVectorEnv.reset(seed=seed)`` does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from ssp_gym.safety import InactiveBarrier
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper, VectorSafetyFilter

SHELLS = ("env", "vector")


def _split(info: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env ``i``'s entries of a vector info (the ``_key`` masks say which it has)."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key.startswith("_"):
            continue
        mask = info.get("_" + key)
        if mask is not None and not mask[i]:
            continue
        if isinstance(value, dict):
            out[key] = _split(value, i)
        else:
            out[key] = None if value is None else value[i]
    return out


class Shells:
    """``n`` envs from ``make`` under either shell (module docstring).

    Args:
        shell: ``"env"`` or ``"vector"``.
        make: a new unfiltered env (``inner`` wrappers go between it and the filter).
        n: how many envs.
        task_space: the behavioural row's ``TaskSpec`` fields (``None``: none): per env a
            :class:`~ssp_gym.wrappers.TaskSpaceWrapper` inside the filter, for the vector
            filter ``task_space=``.
        **options: the filter's options (the same for both shells).
    """

    def __init__(self, shell: str, make: Callable[[], gym.Env], n: int = 1,
                 task_space: dict[str, Any] | None = None, **options: Any) -> None:
        if shell not in SHELLS:
            raise ValueError(f"shell must be one of {SHELLS}, got {shell!r}")
        self.shell, self.n = shell, n
        if shell == "env":
            self.envs = []
            for _ in range(n):
                env = make()
                if task_space is not None:
                    env = TaskSpaceWrapper(env, **task_space)
                self.envs.append(SafetyFilterWrapper(env, **options))
            self.vec = None
        else:
            self.envs = None
            self.vec = VectorSafetyFilter(
                SyncVectorEnv([make] * n, autoreset_mode=AutoresetMode.SAME_STEP),
                task_space=task_space, **options)

    # ------------------------------------------------------------------ stepping
    def reset(self, seed: int = 0) -> list[Any]:
        """Reset every env (env ``i`` with ``seed + i``); the observations."""
        if self.vec is None:
            return [env.reset(seed=seed + i)[0] for i, env in enumerate(self.envs)]
        obs, _ = self.vec.reset(seed=seed)
        return self._obs_list(obs)

    def step(self, actions: Any) -> tuple[list[Any], list[dict[str, Any]], np.ndarray]:
        """Step every env with its row of ``actions``: per-env observations, infos and
        whether each episode ended."""
        if self.vec is None:
            out = [env.step(a) for env, a in zip(self.envs, actions)]
            done = np.array([o[2] or o[3] for o in out])
            return [o[0] for o in out], [o[4] for o in out], done
        obs, _, term, trunc, info = self.vec.step(np.asarray(actions))
        done = np.logical_or(term, trunc)
        obs_list, infos = self._obs_list(obs), []
        for i in range(self.n):
            mine = _split(info, i)
            final = mine.pop("final_info", None)
            if done[i] and final is not None:  # the ended episode's last step, not the reset
                obs_list[i] = mine.pop("final_obs")
                mine = {**final, **{k: mine[k] for k in ("safety", "safety_episode")
                                    if k in mine}}
            infos.append(mine)
        return obs_list, infos, done

    def step_one(self, action: Any) -> tuple[Any, dict[str, Any]]:
        """:meth:`step` for one env: its observation and info."""
        obs, infos, _ = self.step(np.asarray(action)[None])
        return obs[0], infos[0]

    def _obs_list(self, obs: Any) -> list[Any]:
        return list(gym.vector.utils.iterate(self.vec.observation_space, obs))

    # ------------------------------------------------------------------ introspection
    def unwrapped(self, i: int = 0) -> Any:
        """Env ``i``'s base env (to call ``set_nogo``, ``oracle_action``, ...)."""
        if self.vec is None:
            return self.envs[i].unwrapped
        return self.vec.env.unwrapped.envs[i].unwrapped

    def sub_env(self, i: int = 0) -> gym.Env:
        """Env ``i`` as a policy built on an env sees it (the filtered env, or the vector
        env's sub-env)."""
        return self.envs[i] if self.vec is None else self.vec.env.unwrapped.envs[i]

    def barriers(self, i: int = 0) -> list[Any]:
        """The barriers env ``i``'s QP enforces now (padding rows left out)."""
        if self.vec is None:
            return list(self.envs[i].safety_filter.barriers)
        return [b for b in self.vec.core.systems[i].rows.barriers
                if not isinstance(b, InactiveBarrier)]

    def adapter(self, i: int = 0) -> Any:
        """Env ``i``'s bound adaptation."""
        return self.envs[i].adapter if self.vec is None else self.vec.adapters[i]

    def bounds(self, i: int = 0) -> tuple[np.ndarray | None, np.ndarray | None, float]:
        """``e_sdot``, ``e_s`` and the actuator gain env ``i``'s next QP uses."""
        if self.vec is None:
            filt = self.envs[i].safety_filter
            return filt.e_sdot, filt.e_s, filt.gain_max
        sys = self.vec.core.systems[i]
        return sys.e_sdot, sys.e_s, sys.gain

    @property
    def plant(self) -> Any:
        """The resolved model (the same for every env)."""
        return self.envs[0].plant if self.vec is None else self.vec.plant

    def close(self) -> None:
        """Close every env."""
        if self.vec is None:
            for env in self.envs:
                env.close()
        else:
            self.vec.close()


def cores(env: Shells) -> list[Any]:
    """The filter cores behind a :class:`Shells` (one per env, or the vector filter's)."""
    return [e.core for e in env.envs] if env.vec is None else [env.vec.core]
