"""The PSM env's constructor settings: their limits and the check that runs before a simulator.

:func:`check_settings` checks the arguments of :class:`~ssp_gym.envs.psm_env.PSMEnv` (and so of
every task and the bimanual env) against the limits below, each with the reason it exists, so
that a bad setting raises a clear ``TypeError`` / ``ValueError`` instead of a simulator that
misbehaves. The limits are module constants so that a measurement may lift one on purpose
(``benchmarks/physics_step.py`` lifts ``MAX_PHYSICS_DT``); :mod:`ssp_gym.envs.psm_env`
re-exports them under their old names.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ssp_gym.envs.arm import YAW_LIMIT
from ssp_gym.envs.clips import WORKSPACE_HIGH, WORKSPACE_LOW
from ssp_gym.validation import check_bool, check_choice, check_int, check_real

__all__ = [
    "MAX_PHYSICS_DT",
    "MAX_PHYSICS_SUBSTEPS",
    "MAX_POSITION_STEP",
    "MAX_RENDER_SIZE",
    "MAX_YAW_STEP",
    "check_settings",
]

#: Largest accepted ``render_width`` / ``render_height``, pixels: PyBullet's TinyRenderer
#: allocates the frame buffers without checks and aborts the process on absurd sizes.
MAX_RENDER_SIZE = 4096
#: Largest physics step ``control_dt / physics_substeps``, seconds. PyBullet's contact solver
#: lets the objects resting on the tray (the needle, 1.6 mm thick; the gauze, 1 mm) sink into it
#: the deeper the coarser the step, and past a few milliseconds more than this step they fall
#: through it (and every task with an object fails); this limit keeps a margin of about a sixth
#: below that step (``python benchmarks/physics_step.py``, table in
#: ``benchmarks/PHYSICS_STEP.md``).
MAX_PHYSICS_DT = 0.02
#: Most physics substeps per control step: one ``step`` runs them all (a stepSimulation and a
#: zone check each), so this bounds the work of a step (see ``benchmarks/PHYSICS_STEP.md``).
MAX_PHYSICS_SUBSTEPS = 1000
#: Largest ``max_position_step``, metres: the position target is clipped to the workspace box,
#: whose widest side is 0.1 m, so a larger step cannot move the target further.
MAX_POSITION_STEP = float(np.max(WORKSPACE_HIGH - WORKSPACE_LOW))
#: Largest ``max_yaw_step``, rad: yaw targets are clipped to ``+-YAW_LIMIT``.
MAX_YAW_STEP = 2 * YAW_LIMIT


def check_settings(
    render_mode: str | None,
    render_modes: Sequence[str],
    terminate_on_collision: Any,
    control_dt: Any,
    physics_substeps: Any,
    max_position_step: Any,
    max_yaw_step: Any,
    servo_time_constant: Any,
    render_width: Any,
    render_height: Any,
) -> tuple[bool, float, int, float, float, float]:
    """Check the env's settings (``render_mode`` one of ``render_modes``, the env's
    ``metadata``) and return ``(terminate_on_collision, control_dt, physics_substeps,
    max_position_step, max_yaw_step, servo_time_constant)`` as checked; the first bad one
    raises, in this order."""
    if render_mode is not None:
        check_choice("render_mode", render_mode, render_modes)
    terminate_on_collision = check_bool("terminate_on_collision", terminate_on_collision)
    physics_substeps = check_int(
        "physics_substeps", physics_substeps, low=1, high=MAX_PHYSICS_SUBSTEPS,
        why="every substep is simulated and checked against the zones within one step()")
    control_dt = check_real(
        "control_dt", control_dt, low=0.0, low_open=True,
        high=MAX_PHYSICS_DT * physics_substeps,
        why=f"the physics step control_dt / physics_substeps must stay <= {MAX_PHYSICS_DT} s "
        "(a coarser step lets the needle and the gauze sink into and fall through the "
        "tray); raise physics_substeps for a longer control period")
    max_position_step = check_real(
        "max_position_step", max_position_step, low=0.0, low_open=True,
        high=MAX_POSITION_STEP, why="metres per unit action; the target is clipped to the "
        "workspace box, so a larger step moves it no further")
    max_yaw_step = check_real(
        "max_yaw_step", max_yaw_step, low=0.0, low_open=True, high=MAX_YAW_STEP,
        why="rad per unit action; yaw targets are clipped to +-90 degrees")
    servo_time_constant = check_real(
        "servo_time_constant", servo_time_constant,
        low=control_dt / physics_substeps,
        why="seconds; the servos remove at most the whole error in one physics step "
        "(control_dt / physics_substeps), so a shorter time constant cannot be realised")
    for name, size in (("render_width", render_width), ("render_height", render_height)):
        check_int(name, size, low=1, high=MAX_RENDER_SIZE, why="pixels")
    return (terminate_on_collision, control_dt, physics_substeps, max_position_step,
            max_yaw_step, servo_time_constant)
