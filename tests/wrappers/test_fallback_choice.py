"""When even the spatial rows are infeasible, the filter brakes rather than take a max-margin
action whose predicted next state is worse (FilterCore._safer_fallback), in both shells.

The case is one the full stress profile found: PegTransfer with its cylinder on a plant twice as
fast as the model (``max_position_step=0.01``, ``allow_model_mismatch=True``). The expert's first
full-speed step brings the tool 3.5 mm from the zone; the residual it shows inflates the bounds
past what any action can certify, and the max-margin action, trading the barriers' linearised
rows against each other, stepped 5.7 mm into the zone.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from shells import SHELLS, Shells

import ssp_gym  # noqa: F401  (registers the ids)

SEED = 22


@pytest.mark.filterwarnings("ignore:safety filter:RuntimeWarning")  # the declared mismatch
@pytest.mark.parametrize("shell", SHELLS)
def test_infeasible_rows_brake_instead_of_stepping_into_the_zone(shell: str) -> None:
    env = Shells(shell, lambda: gym.make("SSP/PegTransfer-v0", nogo="cylinder",
                                         max_position_step=0.01), n=1,
                 allow_model_mismatch=True)
    obs = env.reset(seed=SEED)[0]
    collided, fallbacks, success, done = 0, set(), False, False
    while not done:
        action = env.unwrapped().oracle_action(obs)
        out, infos, ended = env.step(np.asarray(action)[None])
        obs, info, done = out[0], infos[0], bool(ended[0])
        collided += bool(info["collision"])
        fallbacks.add(info["safety"]["fallback"])
        success = success or bool(info.get("is_success", False))
    assert collided == 0  # at every physics substep (the env's own check)
    assert "zero" in fallbacks  # the case did reach infeasible rows, and braked
    assert success  # and braking did not freeze the arm for good
