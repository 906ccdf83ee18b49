"""Seeded rollouts pinned by ``test_rollout_pinned.py``: a few tasks with zones, the scripted
expert's action plus seeded noise (so that some steps touch the zones), every observation
and the numeric infos of every step. ``python tests/envs/rollout_pin.py`` rewrites the stored
reference (only do that for a deliberate change of the dynamics)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401

DATA = Path(__file__).with_name("data") / "rollout_pin.npz"
#: (key, env id, nogo, reset seed, steps)
CASES = (
    ("reach_cyl", "SSP/NeedleReach-v0", "cylinder", 3, 60),
    ("reach_sph", "SSP/NeedleReach-v0", "sphere", 4, 40),
    ("gauze_sph", "SSP/GauzeRetrieve-v0", "sphere", 5, 60),
    ("peg_cyl", "SSP/PegTransfer-v0", "cylinder", 6, 60),
)
INFO_KEYS = ("is_success", "collision", "cost", "safe_margin", "tool_margin")


def rollout(env_id: str, nogo: str, seed: int, steps: int) -> dict[str, np.ndarray]:
    """Observations ``(steps + 1, ...)`` and infos ``(steps + 1, len(INFO_KEYS))``."""
    env = gym.make(env_id, nogo=nogo)
    rng = np.random.default_rng(seed)
    try:
        obs, info = env.reset(seed=seed)
        rows = {k: [obs[k]] for k in obs}
        infos = [[float(info[k]) for k in INFO_KEYS]]
        for _ in range(steps):
            a = env.unwrapped.oracle_action(obs) + rng.normal(0.0, 0.6, 5)
            obs, _, term, trunc, info = env.step(np.clip(a, -1.0, 1.0).astype(np.float32))
            for k in obs:
                rows[k].append(obs[k])
            infos.append([float(info[k]) for k in INFO_KEYS])
            if term or trunc:
                break
    finally:
        env.close()
    out = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    out["info"] = np.asarray(infos)
    return out


def record_all() -> dict[str, np.ndarray]:
    """Every case's arrays, keyed ``<case>/<name>``."""
    return {f"{key}/{name}": arr for key, env_id, nogo, seed, steps in CASES
            for name, arr in rollout(env_id, nogo, seed, steps).items()}


if __name__ == "__main__":
    np.savez_compressed(DATA, **record_all())
    print(f"wrote {DATA}")
