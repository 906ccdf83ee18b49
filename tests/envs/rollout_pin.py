"""Seeded rollouts pinned by ``test_rollout_pinned.py``: a few tasks with zones, the scripted
expert's action plus seeded noise (so that some steps touch the zones; in the grasping cases
the jaws hold the object while the tool moves), every observation, the numeric infos and
whether an object is held, at every step. ``python tests/envs/rollout_pin.py`` rewrites the stored
reference (only do that for a deliberate change of the dynamics)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import ssp_gym  # noqa: F401

DATA = Path(__file__).with_name("data") / "rollout_pin.npz"
#: (key, env id, nogo, reset seed, steps, action noise std)
CASES = (
    ("reach_cyl", "SSP/NeedleReach-v0", "cylinder", 3, 60, 0.6),
    ("reach_sph", "SSP/NeedleReach-v0", "sphere", 4, 40, 0.6),
    ("gauze_sph", "SSP/GauzeRetrieve-v0", "sphere", 5, 60, 0.6),
    ("peg_cyl", "SSP/PegTransfer-v0", "cylinder", 6, 60, 0.6),
    ("pick_cyl_held", "SSP/NeedlePick-v0", "cylinder", 2, 100, 0.3),
    ("peg_sph_held", "SSP/PegTransfer-v0", "sphere", 1, 100, 0.3),
)
INFO_KEYS = ("is_success", "collision", "cost", "safe_margin", "tool_margin")


def rollout(env_id: str, nogo: str, seed: int, steps: int, noise: float
            ) -> dict[str, np.ndarray]:
    """Observations ``(steps + 1, ...)``, infos ``(steps + 1, len(INFO_KEYS))`` and the held
    flag ``(steps + 1,)``."""
    env = gym.make(env_id, nogo=nogo)
    rng = np.random.default_rng(seed)
    try:
        obs, info = env.reset(seed=seed)
        rows = {k: [obs[k]] for k in obs}
        infos = [[float(info[k]) for k in INFO_KEYS]]
        held = [float(env.unwrapped.grasped)]
        for _ in range(steps):
            a = env.unwrapped.oracle_action(obs) + rng.normal(0.0, noise, 5)
            obs, _, term, trunc, info = env.step(np.clip(a, -1.0, 1.0).astype(np.float32))
            for k in obs:
                rows[k].append(obs[k])
            infos.append([float(info[k]) for k in INFO_KEYS])
            held.append(float(env.unwrapped.grasped))
            if term or trunc:
                break
    finally:
        env.close()
    out = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    out["info"] = np.asarray(infos)
    out["held"] = np.asarray(held)
    return out


def record_all() -> dict[str, np.ndarray]:
    """Every case's arrays, keyed ``<case>/<name>``."""
    return {f"{key}/{name}": arr for key, env_id, nogo, seed, steps, noise in CASES
            for name, arr in rollout(env_id, nogo, seed, steps, noise).items()}


if __name__ == "__main__":
    np.savez_compressed(DATA, **record_all())
    print(f"wrote {DATA}")
