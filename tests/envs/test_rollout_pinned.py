"""Seeded rollouts with zones are pinned: the env's step path (physics, zone checks at every
substep, tool-point geometry, observations) must reproduce the stored arrays exactly, so a
speed-up of the hot path cannot silently change trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from rollout_pin import CASES, DATA, rollout


@pytest.mark.parametrize("key, env_id, nogo, seed, steps, noise", CASES,
                         ids=[c[0] for c in CASES])
def test_seeded_rollout_is_unchanged(key: str, env_id: str, nogo: str, seed: int,
                                     steps: int, noise: float) -> None:
    ref = np.load(DATA)
    got = rollout(env_id, nogo, seed, steps, noise)
    assert got["info"][:, 1].any(), "the pinned rollout must touch a zone"
    if key.endswith("_held"):
        assert got["held"].sum() > 10, "the grasping rollout must carry the object"
    for name, arr in got.items():
        np.testing.assert_array_equal(arr, ref[f"{key}/{name}"], err_msg=f"{key}/{name}")
