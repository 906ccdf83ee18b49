"""The benchmark's figures: :func:`plot_bars` (collision rate and success without violation per
method) and :func:`plot_trajectory` (a filtered trajectory with its zone and reference path, and
the safe margin along it, as the paper's trajectory figure), and :func:`pick_trajectory`, the
cell that figure shows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ssp_gym.benchmark.grid.naming import cell_constraints, method_name, row_order
from ssp_gym.envs.registration import task_name

__all__ = ["pick_trajectory", "plot_bars", "plot_trajectory"]


def plot_bars(summary: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Grouped bars: collision rate and success without violation per method, one panel per
    (zone, task), with the std over seeds as error bars."""
    # (here, not at the top: start-up time, matplotlib loads on first use)
    import matplotlib

    matplotlib.use("Agg")
    # (start-up time, as above)
    import matplotlib.pyplot as plt

    panels = sorted({(r["zone"], r["task"]) for r in summary}, key=lambda zt: row_order(
        {"zone": zt[0], "task": zt[1], "algo": "", "safety": False}))
    ncols = min(4, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.4 * nrows), squeeze=False)
    for ax, (zone, task) in zip(axes.flat, panels):
        rows = [r for r in summary if r["zone"] == zone and r["task"] == task]
        x = np.arange(len(rows))
        w = 0.38
        ax.bar(x - w / 2, [r["collision"] for r in rows], w, yerr=[r["collision_std"]
               for r in rows], color="#d62728", label="collision rate", capsize=2)
        ax.bar(x + w / 2, [r["success_no_violation"] for r in rows], w,
               yerr=[r["success_no_violation_std"] for r in rows], color="#2ca02c",
               label="success w/o violation", capsize=2)
        ax.set_xticks(x, [r["method"] for r in rows], rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 1.08)
        ax.set_title(f"{task}, {zone}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _zone_surface(zone: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 30), np.linspace(0, np.pi, 15))
    c = np.asarray(zone["center"], dtype=float)
    r = float(zone["radius"])
    if zone["type"] == "sphere":
        return (c[0] + r * np.cos(u) * np.sin(v), c[1] + r * np.sin(u) * np.sin(v),
                c[2] + r * np.cos(v))
    axis = np.asarray(zone["axis"], dtype=float)
    axis = axis / np.linalg.norm(axis)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.linspace(-0.5, 0.5, 15)[:, None] * float(zone["length"])
    ang = np.linspace(0, 2 * np.pi, 30)[None, :]
    pts = [c[i] + t * axis[i] + r * (np.cos(ang) * e1[i] + np.sin(ang) * e2[i])
           for i in range(3)]
    return pts[0], pts[1], pts[2]


def plot_trajectory(result: dict[str, Any], path: str | Path,
                    bare: dict[str, Any] | None = None) -> Path:
    """The paper's trajectory figure for one recorded cell: the tip's path in 3-D with the zone
    and the reference path (and the bare policy's path, when ``bare`` is given), and below it
    the safe margin (mm) per step with the steps where the filter intervened shaded."""
    # (here, not at the top: start-up time, matplotlib loads on first use)
    import matplotlib

    matplotlib.use("Agg")
    # (start-up time, as above)
    import matplotlib.pyplot as plt

    from ssp_gym.benchmark.paths.report import shade_runs

    traj = result["trajectory"]
    cell = result["cell"]
    tip = np.asarray(traj["tip"]) * 1e3
    ref = np.asarray(traj["reference"]) * 1e3
    fig = plt.figure(figsize=(6.4, 8.0))
    ax = fig.add_subplot(2, 1, 1, projection="3d")
    for zone in traj["zones"]:
        xs, ys, zs = _zone_surface(zone)
        ax.plot_wireframe(xs * 1e3, ys * 1e3, zs * 1e3, color="#d62728", alpha=0.35,
                          linewidth=0.6, rstride=2, cstride=2)
    ax.plot(*ref.T, "--", color="0.4", lw=1.2, label="reference path")
    if bare is not None and bare.get("trajectory"):
        b = np.asarray(bare["trajectory"]["tip"]) * 1e3
        ax.plot(*b.T, color="#ff7f0e", lw=1.0, alpha=0.8,
                label=method_name(bare["cell"]["algo"], False))
    ax.plot(*tip.T, color="#1f77b4", lw=1.8, label=method_name(cell["algo"], cell["safety"]))
    ax.scatter(*tip[0], color="k", s=12)
    pts = np.concatenate([tip, ref] + [np.stack([a.ravel() * 1e3 for a in _zone_surface(z)], 1)
                                       for z in traj["zones"]])
    mid, half = 0.5 * (pts.max(0) + pts.min(0)), 0.5 * float((pts.max(0) - pts.min(0)).max())
    ax.set_xlim(mid[0] - half, mid[0] + half)  # equal scale on the three axes: a sphere
    ax.set_ylim(mid[1] - half, mid[1] + half)  # looks like one
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(fontsize=8)
    ax.set_title(f"{task_name(cell['task'])}, {cell['zone']} zone "
                 f"(reset seed {traj['reset_seed']})", fontsize=10)
    ax2 = fig.add_subplot(2, 1, 2)
    margin = np.asarray(traj["margin_mm"])
    steps = np.arange(1, len(margin) + 1)
    ax2.plot(steps, margin, color="#1f77b4", label="safe margin (min over tool points)")
    if bare is not None and bare.get("trajectory"):
        bm = np.asarray(bare["trajectory"]["margin_mm"])
        ax2.plot(np.arange(1, len(bm) + 1), bm, color="#ff7f0e", alpha=0.8, label="bare policy")
    shade_runs(ax2, [bool(x) for x in traj["intervened"]])
    ax2.axhline(0.0, color="#d62728", lw=1.0)
    ax2.set_xlabel("control step")
    ax2.set_ylabel("margin (mm)")
    ax2.set_title("safe margin along the trajectory (shaded: filter active)", fontsize=10)
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def pick_trajectory(results: Sequence[dict[str, Any]]) -> tuple[Any, Any]:
    """The paper's figure case (NeedlePick, cylinder, SSP-CLF) when it was run, else the first
    filtered cell with a trajectory; and its bare twin."""
    recorded = [r for r in results if r.get("trajectory")]
    preferred = [r for r in recorded if r["cell"]["safety"] and r["cell"]["algo"] == "clf"
                 and r["cell"]["task"] == "SSP/NeedlePick-v0" and r["cell"]["zone"] == "cylinder"]
    filtered = preferred or [r for r in recorded if r["cell"]["safety"]]
    if not filtered:
        return None, None
    # the joint QP (the paper's SSP) before the ablation's rows
    best = min(filtered, key=lambda r: (cell_constraints(r["cell"]) != "joint", r["cell"]["seed"]))
    c = best["cell"]
    twin = [r for r in recorded if not r["cell"]["safety"] and all(
        r["cell"][k] == c[k] for k in ("task", "zone", "algo", "seed"))]
    return best, (twin[0] if twin else None)
