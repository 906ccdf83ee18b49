"""Where the PSM's checked tool points are: from PyBullet link frames, and bounded over the
workspace for a safety filter whose state is the tip position.

The env checks five points of the distal tool segment at every physics substep (the wrist-pitch
point, the wrist-yaw point, the tool tip and the midpoints between them, in that order). Their
positions come from the link frames of DH links 4 and 5 (:func:`tool_points_from_frames`);
:func:`tool_point_geometry` bounds where they can be relative to the tip over the workspace.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ssp_gym.envs import kinematics as kin

__all__ = ["TOOL_COLUMN", "tool_column", "tool_point_geometry", "tool_points_from_frames",
           "zone_margins"]

#: Heights (metres) above the tip of the checked tool points with the tool pointing down, and
#: the share of the wrist link's horizontal lean each has: the wrist-yaw point (and the midpoint
#: below it) is straight above the tip; the wrist-pitch point leans towards the shaft by up to
#: ``WRIST_LINK * sin(shaft tilt)``, the midpoint between the two wrist points by half that.
TOOL_COLUMN = ((0.0, 0.0), (0.0051, 0.0), (0.0102, 0.0), (0.0146, 0.5), (0.0190, 1.0))
#: Slack (metres) added to the wrist's lean in :func:`tool_column`: the shaft passes the
#: wrist-pitch point, not the tip, so the tilt read at the tip is slightly off.
LEAN_SLACK = 0.001


def tool_column(point: np.ndarray, rcm: np.ndarray) -> list[tuple[float, np.ndarray, float]]:
    """Where the checked tool stands with its tip at ``point`` (arm pivoting at ``rcm``), for
    checking that zones leave room for it: ``(height, point above the tip, slack)`` per entry of
    ``TOOL_COLUMN``; a zone must keep ``slack`` metres more than its clearance from that point,
    the share of the wrist's horizontal lean (``WRIST_LINK * sin(shaft tilt)`` plus
    ``LEAN_SLACK``) the point can have."""
    shaft = point - rcm
    sin_tilt = float(np.hypot(shaft[0], shaft[1]) / np.linalg.norm(shaft))
    lean = kin.WRIST_LINK * sin_tilt + LEAN_SLACK
    return [(height, point + [0.0, 0.0, height], share * lean) for height, share in TOOL_COLUMN]


def tool_points_from_frames(frames: np.ndarray) -> np.ndarray:
    """The 5 checked tool points ``(n, 5, 3)`` of ``n`` link-frame rows ``(n, 10)``: the origins
    of links 4 and 5 and link 5's quaternion ``(x, y, z, w)``. The tip is ``o6 +
    TOOL_TIP_OFFSET`` times the y axis of frame 6, read from the quaternion."""
    o5 = frames[:, 0:3]
    o6 = frames[:, 3:6]
    x, y, z, w = frames[:, 6], frames[:, 7], frames[:, 8], frames[:, 9]
    off = kin.TOOL_TIP_OFFSET
    tip = np.empty_like(o6)
    tip[:, 0] = o6[:, 0] + off * 2.0 * (x * y - z * w)
    tip[:, 1] = o6[:, 1] + off * (1.0 - 2.0 * (x * x + z * z))
    tip[:, 2] = o6[:, 2] + off * 2.0 * (y * z + x * w)
    return np.stack((o5, o6, tip, 0.5 * (o5 + o6), 0.5 * (o6 + tip)), axis=1)


def zone_margins(zones: Sequence[Any], points: np.ndarray,
                 centers: Sequence[np.ndarray | None] | None = None) -> tuple[float, float]:
    """Smallest signed distance to any zone of the tips (every 5th point, from index 2) and of
    all ``points`` ``(5 k, 3)`` (``k`` sets of the 5 tool points); ``inf`` without zones.
    ``centers[i]`` (optional, ``(5 k, 3)`` or ``None``): zone ``i``'s centre for each point (a
    moving zone at each point's time)."""
    tip_m = math.inf
    tool_m = math.inf
    for i, zone in enumerate(zones):
        c = None if centers is None else centers[i]
        d = zone.signed_distance(points) if c is None else zone.signed_distance(points, c)
        tip_m = min(tip_m, float(d[2::5].min()))
        tool_m = min(tool_m, float(d.min()))
    return tip_m, tool_m


def tool_point_geometry(rcm: np.ndarray, workspace_low: np.ndarray, workspace_high: np.ndarray,
                        pad: float = 0.001) -> dict[str, Any]:
    """How the checked tool points hang off the tip, for a safety filter whose state is the
    tip position: point ``k`` lies within ``radius[k]`` of

        ``phi_k(tip) = tip + base[k] + lever[k] * (e_z + v(tip) / |v(tip)|) / 2``,
        ``v(tip) = pivot - tip``,

    for **every** tip position in the workspace box (grown by ``pad`` metres) and every yaw,
    with roll and pitch held. Keys: ``base (K, 3)``, ``lever (K,)``, ``radius (K,)`` (metres)
    and ``pivot (3,)``, in the order of :func:`tool_points_from_frames`.

    Why: the wrist-yaw point sits ``T = TOOL_TIP_OFFSET`` straight above the tip, so
    ``v = RCM - wrist-yaw point`` is the shaft's direction (``pivot = RCM - T e_z``). The
    wrist-pitch point is ``W = WRIST_LINK`` further along a unit vector ``u``: ``v`` projected
    onto the plane normal to the (horizontal) yaw axis (see
    :func:`ssp_gym.envs.kinematics.inverse_kinematics`). With ``alpha`` the tilt of ``v``
    and ``t`` that of ``u``: ``u . e_z = cos t`` and ``u . v/|v| = cos(alpha) / cos(t)``, so
    ``|u - (e_z + v/|v|)/2|^2 = 1 + (1 + cos alpha)/2 - (cos t + cos(alpha)/cos t)``, at
    most ``1 + (1 + cos alpha)/2 - 2 sqrt(cos alpha)`` over ``t`` and growing with
    ``alpha``; the largest ``alpha`` over the workspace (a top corner of the box) gives the
    radius (``W`` times it, about 2.5 mm; the midpoint gets half). The other points are
    exact (radius 0). The yaw alone turns the wrist-pitch point by up to ``W sin alpha``
    (about 4.6 mm), which is why offsets read at one pose (``PSMEnv.tool_point_offsets``)
    do not bound it.
    """
    if not (pad >= 0 and math.isfinite(pad)):
        raise ValueError(f"pad must be a non-negative number of metres, got {pad}")
    low, high = np.asarray(workspace_low) - pad, np.asarray(workspace_high) + pad
    t_off, w = kin.TOOL_TIP_OFFSET, kin.WRIST_LINK
    dx = max(abs(rcm[0] - low[0]), abs(rcm[0] - high[0]))
    dy = max(abs(rcm[1] - low[1]), abs(rcm[1] - high[1]))
    dz = rcm[2] - high[2] - t_off  # the wrist-yaw point is highest above the top face
    if dz <= 0:
        raise ValueError("the workspace reaches the RCM: no tilt bound")
    cos_a = math.cos(math.atan2(math.hypot(dx, dy), dz))
    spread = math.sqrt(max(1.0 + 0.5 * (1.0 + cos_a) - 2.0 * math.sqrt(cos_a), 0.0))
    up = np.array([0.0, 0.0, t_off])
    base = np.stack([up, up, np.zeros(3), up, 0.5 * up])
    lever = np.array([w, 0.0, 0.0, 0.5 * w, 0.0])
    return {"base": base, "lever": lever, "radius": lever * spread, "pivot": rcm - up}
