"""End to end (small version of benchmarks/usefulness.py, which measures all four tasks): the
filtered scripted expert under each fault of issue 36 keeps working, with no collision at any
physics substep."""

from __future__ import annotations

import math

import pytest

from ssp_gym.benchmark.stress.usefulness import usefulness

#: Two tasks (one without, one with a grasp), both zone shapes, two seeds per fault.
TASKS = ("SSP/NeedleReach-v0", "SSP/GauzeRetrieve-v0")


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["delay_1", "delay_2", "plant_step_2x", "servo_3x",
                                   "gain_1.5", "noise_1mm"])
def test_filtered_expert_stays_useful_and_safe_under_the_fault(fault: str) -> None:
    r = usefulness([fault], tasks=TASKS, seeds=(0, 1))[fault]
    assert r["episodes"] == 8
    assert r["filtered_collided"] == 0 and r["filtered_collision_steps"] == 0
    if r["bare_success"] > 0:
        assert r["ratio"] >= 0.9, r
    else:  # the bare expert itself fails under the fault (a two-step delay): nothing to keep
        assert math.isnan(r["ratio"])
