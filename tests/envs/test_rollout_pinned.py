"""Seeded rollouts with zones are pinned: the env's step path (physics, zone checks at every
substep, tool-point geometry, observations) must reproduce the stored arrays, so a speed-up of
the hot path cannot silently change trajectories.

"Reproduce" is to 1e-12 (absolute; metres, radians), not bit for bit: numpy picks its SIMD
kernels by CPU, and the same code gives observations up to 1.6e-15 apart on an AVX2 machine
(numpy 2.4.6, X86_V3) and on the machine that recorded the arrays. A changed trajectory
differs by many orders of magnitude more, and the collision and carrying flags (0 or 1) can
only match exactly."""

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
        want = ref[f"{key}/{name}"]
        if np.issubdtype(np.asarray(want).dtype, np.floating):
            np.testing.assert_allclose(arr, want, rtol=0.0, atol=1e-12, err_msg=f"{key}/{name}")
        else:
            np.testing.assert_array_equal(arr, want, err_msg=f"{key}/{name}")
