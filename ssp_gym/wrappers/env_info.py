"""What the wrappers read of the env they wrap, in one place: its safety contract, its control
period and the id it was registered under."""

from __future__ import annotations

import gymnasium as gym

from ssp_gym.safety import SafetyEnv

__all__ = ["env_contract", "env_control_dt", "registered_env_id"]


def env_contract(env: gym.Env) -> SafetyEnv | None:
    """``env.unwrapped`` when it implements :class:`ssp_gym.safety.SafetyEnv`, else ``None``."""
    base = env.unwrapped
    return base if isinstance(base, SafetyEnv) else None


def env_control_dt(env: gym.Env) -> float | None:
    """The env's control period: the contract's, or a public ``control_dt`` of any env."""
    dt = getattr(env.unwrapped, "control_dt", None)
    return None if dt is None else float(dt)


def registered_env_id(env: gym.Env) -> str | None:
    """The registered id the env was made with (the task's id for the ``SSP/Safe*`` ids)."""
    spec = getattr(env, "spec", None) or getattr(env.unwrapped, "spec", None)
    return getattr(spec, "id", None)
