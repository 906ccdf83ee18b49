"""Behaviour frames: where each SSP task's behavioural barrier measures the tool from.

A task's behavioural barrier (:class:`~ssp_gym.wrappers.TaskSpaceWrapper`) keeps the tool near
the states of scripted demonstrations. Those were recorded in *other* episodes, with other
object poses and goals, so in world coordinates they only cover goals near their own. In a
*behaviour frame* they transfer: at every step the task says which phase it is in (the object
not yet held, the object carried...) and which pose that phase is about (its *anchor*: the
object to grasp, the goal to carry to), and the tube measures the tool pose relative to that
anchor, against the demonstration states of the same phase measured relative to theirs.

:meth:`PSMEnv.behaviour_frame <ssp_gym.envs.psm_env.PSMEnv.behaviour_frame>` returns ``(anchor,
phase)`` for a goal-dict observation (or a batch of them):

* ``anchor``: ``(..., 6)`` a pose ``[x, y, z, roll, pitch, yaw]`` in the layout of the tool pose
  (``observation[0:6]``); the tube reads ``tool pose - anchor``. An entry of ``0`` measures that
  coordinate absolutely (the tool's roll and pitch, which the env holds at zero; the yaw where
  the expert holds it at zero); the tool's own value leaves it unmeasured (the relative
  coordinate is then zero for the tool and for every demonstration: the yaw while an object is
  carried to a goal point, which has no orientation);
* ``phase``: ``(...)`` integers indexing the task's ``behaviour_phases`` (their names).

Both are functions of the observation alone (``observation`` and ``desired_goal``, nothing the
env keeps), so the same call reads the frames of recorded demonstrations. The anchors are
things at rest within a phase (an object lying on the tray, a goal point); a held object moves
with the tool and is never an anchor: while it is held the anchor is where it must go.

The helpers below build those arrays; the tasks (:mod:`ssp_gym.envs.tasks`) say which anchor each
phase has.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["POSE_SIZE", "frame_arrays", "pose_anchor"]

#: Entries of the tool pose ``[x, y, z, roll, pitch, yaw]`` an anchor has.
POSE_SIZE = 6


def frame_arrays(obs: Any) -> tuple[np.ndarray, np.ndarray]:
    """``observation (..., d)`` and ``desired_goal (..., 3)`` of a goal-dict observation (one
    or a batch) as float arrays, with a clear error for anything else."""
    if not isinstance(obs, dict) or "observation" not in obs or "desired_goal" not in obs:
        got = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
        raise ValueError(
            "behaviour_frame needs a goal-dict observation with 'observation' and "
            f"'desired_goal' entries (one or a batch), got {got}"
        )
    o = np.asarray(obs["observation"], dtype=np.float64)
    g = np.asarray(obs["desired_goal"], dtype=np.float64)
    if o.ndim == 0 or g.ndim == 0 or g.shape[-1] != 3 or o.shape[:-1] != g.shape[:-1]:
        raise ValueError(
            f"observation {o.shape} and desired_goal {g.shape} must be (..., d) and (..., 3) "
            "with the same leading shape"
        )
    return o, g


def pose_anchor(position: np.ndarray, yaw: np.ndarray | float = 0.0) -> np.ndarray:
    """``(..., 6)`` anchors at ``position (..., 3)`` with roll and pitch ``0`` and ``yaw``
    (broadcast; ``0`` measures the tool's yaw absolutely)."""
    p = np.asarray(position, dtype=np.float64)
    out = np.zeros(p.shape[:-1] + (POSE_SIZE,))
    out[..., :3] = p
    out[..., 5] = yaw
    return out
