"""Outputs of the path-following experiment: ``paths.json``, the Markdown tables, the figures.

Every renderer works from the result dict alone (as :func:`load_result` reads it back), so the
tables and figures can be redone without rerunning the episodes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull

from ssp_gym.benchmark.paths.config import ENV_ID

__all__ = [
    "ABLATION_PNG",
    "JSON_NAME",
    "MARGIN_CLIP_MM",
    "MD_NAME",
    "PAPER_BETA",
    "PAPER_BETA_DEVIATION_M",
    "PAPER_GAMMA",
    "PAPER_GAMMA_MARGIN_M",
    "TRAJECTORY_PNG",
    "load_result",
    "plot_ablation",
    "plot_trajectory",
    "render_markdown",
    "shade_runs",
    "write_outputs",
]

#: The safe-margin panel of the trajectory figure shows at most this much (mm).
MARGIN_CLIP_MM = 10.0
#: Output file names.
JSON_NAME, MD_NAME = "paths.json", "paths.md"
TRAJECTORY_PNG, ABLATION_PNG = "path_trajectory.png", "ablation.png"
#: The paper's gain ablations (its table "Ablation Studies", straight path), in its units
#: (metres): average tracking deviation per CLF gain beta, average safe margin per CBF gain
#: gamma. Its safe margin is its barrier value, whose scale is not ours (its straight path is
#: 0.35 m long).
PAPER_BETA_DEVIATION_M = {5.0: 2.75e-4, 10.0: 1.36e-4, 15.0: 9.39e-5, 20.0: 1.26e-4,
                          25.0: 1.34e-4}
PAPER_GAMMA_MARGIN_M = {5.0: 9.94e-2, 10.0: 7.89e-2, 15.0: 7.35e-2, 20.0: 5.85e-2,
                        25.0: 4.83e-2}
#: The gains the paper picks: beta with the smallest tracking deviation, gamma its trade-off
#: between margin and safety (bold in its table).
PAPER_BETA, PAPER_GAMMA = 15.0, 10.0


def write_outputs(result: dict[str, Any], out: Path | str) -> None:
    """Write ``paths.json``, ``paths.md`` and both figures of ``result`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / JSON_NAME).write_text(json.dumps(result, indent=1) + "\n")
    (out / MD_NAME).write_text(render_markdown(result))
    plot_trajectory(result, out / TRAJECTORY_PNG)
    plot_ablation(result, out / ABLATION_PNG)


def load_result(path: Path | str) -> dict[str, Any]:
    """Read a ``paths.json`` (a file, or the folder holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / JSON_NAME
    return json.loads(p.read_text())


def _mm(stat: dict[str, Any] | float | None, std: bool = False) -> str:
    if isinstance(stat, dict):
        mean, sd = stat.get("mean"), stat.get("std")
    else:
        mean, sd = stat, None
    if mean is None:
        return "–"
    text = _sig(1e3 * mean, 3)
    if std and sd is not None:
        text += f" ± {_sig(1e3 * sd, 2)}"
    return text


def _sig(x: float, digits: int) -> str:
    """``x`` to ``digits`` significant digits in fixed-point notation (no exponent)."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    decimals = max(0, digits - 1 - math.floor(math.log10(abs(x))))
    return f"{x:.{decimals}f}"


def _rate(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def _paper(table: dict[float, float], gain: float) -> str:
    value = table.get(float(gain))
    return "–" if value is None else f"{value:.2e}"


def _gain_summary(abl: dict[str, Any]) -> list[str]:
    """Sentences putting the ablations' gains next to the paper's."""
    lines = []
    betas = [b for b in abl["beta"] if b["mean_deviation_m"]["mean"] is not None]
    if betas:
        best = min(betas, key=lambda b: b["mean_deviation_m"]["mean"])
        lines.append(f"Smallest average tracking deviation at beta = {best['beta']:g} "
                     f"({_mm(best['mean_deviation_m'])} mm); the paper's: beta = "
                     f"{PAPER_BETA:g} ({_paper(PAPER_BETA_DEVIATION_M, PAPER_BETA)} m).")
    gammas = sorted((g for g in abl["gamma"] if g["cbf_phase_dev_m"]["mean"] is not None),
                    key=lambda g: g["gamma"])
    if gammas:
        lo, hi = gammas[0], gammas[-1]
        hits = sum(round(g["collision_rate"] * g["episodes"]) for g in abl["gamma"])
        runs = sum(g["episodes"] for g in abl["gamma"])
        lines.append(
            f"Average safe margin from {_mm(lo['cbf_phase_dev_m'])} mm at gamma = "
            f"{lo['gamma']:g} to {_mm(hi['cbf_phase_dev_m'])} mm at gamma = {hi['gamma']:g} "
            f"(the paper's: {_paper(PAPER_GAMMA_MARGIN_M, lo['gamma'])} to "
            f"{_paper(PAPER_GAMMA_MARGIN_M, hi['gamma'])} m); episodes with a collision: "
            f"{hits} of {runs}. The paper picks gamma = {PAPER_GAMMA:g}, as the tracking "
            "table here does.")
    return lines


def _sampled_data_note(mode: str) -> str:
    if mode == "zoh":
        return ("For every gamma the filter enforces the discrete-time condition b(x_{k+1}) >= "
                "exp(-gamma dt) b(x_k) that the paper's continuous-time one implies over a "
                "held control period: the wrapper's default 'convex' rows at the filter gain "
                "(1 - exp(-gamma dt)) / dt, below 1 / dt = 10 for every gamma.")
    return (f"The filter uses `sampled_data={mode!r}` for every gamma (the default 'convex' "
            "condition needs gamma * dt <= 1, i.e. gamma <= 10).")


def render_markdown(result: dict[str, Any]) -> str:
    """The two Markdown tables (tracking, ablations) of a path-experiment result
    (:func:`~ssp_gym.benchmark.paths.run_path_experiment`)."""
    cfg = result["config"]
    meta = result.get("meta", {})
    lines = [
        "# Reference path following (paper: Experiment with Toy Examples)",
        "",
        f"`{meta.get('env_id', ENV_ID)}`, {cfg['episodes']} episodes per path and condition, "
        f"{cfg['max_steps']} steps each, {meta.get('seeds', '')}. CLF gain beta = "
        f"{cfg['beta']:g}; CLF + CBF: `SafetyFilterWrapper(gamma={cfg['gamma']:g}, "
        f"sampled_data={cfg['sampled_data']!r})` with the default {cfg['nogo']} zone on the "
        f"path; nominal under the filter: {meta.get('nominal_under_filter', '')}.",
        "",
        "All deviations in **millimetres** (10^-3 m); the paper's table uses 10^-4 m (CLF), "
        "10^-2 m (CBF) and 10^-3 m (total). CLF dev.: tip-to-path distance on the steps where "
        "the filter does not intervene; CBF dev.: tip-to-zone-surface distance (safe margin) on "
        "the steps where it does; total: whichever applies, over all steps. Means pooled over "
        "steps, ± the std of the per-episode means. Rates are per episode; CLF only runs with "
        "the zone present but unfiltered, so its collision rate is how often the policy alone "
        "enters the zone. Progress: the fraction of the path covered at the time limit (mean); "
        "success: at the path's end within the time limit.",
        "",
        "| Path | Len. (m) | CLF only: Avg. dev. (mm) | CLF+CBF: CLF dev. (mm) | "
        "CBF dev. (mm) | Total dev. (mm) | CBF steps | Min. margin (mm) | "
        "Progress CLF / CLF+CBF | Success CLF / CLF+CBF | Collision rate CLF / CLF+CBF |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path, row in result["tracking"].items():
        clf, cbf = row["clf_only"], row["clf_cbf"]
        lines.append(
            f"| {path.capitalize()} | {row['path_length_m']:.3f} "
            f"| {_mm(clf['mean_deviation_m'], True)} | {_mm(cbf['clf_phase_dev_m'], True)} "
            f"| {_mm(cbf['cbf_phase_dev_m'], True)} | {_mm(cbf['total_dev_m'], True)} "
            f"| {100 * cbf['cbf_step_fraction']:.0f} % | {_mm(cbf['min_safe_margin_m'])} "
            f"| {_rate(clf['progress'])} / {_rate(cbf['progress'])} "
            f"| {_rate(clf['success_rate'])} / {_rate(cbf['success_rate'])} "
            f"| {_rate(clf['collision_rate'])} / {_rate(cbf['collision_rate'])} |"
        )
    abl = result["ablation"]
    lines += [
        "",
        f"## Gain ablations ({abl['path']} path, {cfg['ablation_episodes']} episodes per gain)",
        "",
        f"CLF gain beta: CLF only, average tracking deviation. CBF gain gamma: CLF + CBF "
        f"(beta = {cfg['beta']:g}), average safe margin = mean tip-to-zone distance on the CBF "
        f"steps. {_sampled_data_note(abl['sampled_data'])} Collision rate: episodes with the "
        "tool inside the zone at some physics substep (collision steps in brackets). Paper: "
        "its table \"Ablation Studies\" (straight path, metres; its safe margin is its "
        "barrier value, not in our scale).",
        "",
        "| Beta | Avg. tracking dev. (mm) | Paper (m) | Success | Gamma | Filter gain | "
        "Avg. safe margin (mm) | Paper (m) | Min. margin (mm) | CBF steps | Success | "
        "Collision rate (steps) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i in range(max(len(abl["beta"]), len(abl["gamma"]))):
        left = ["", "", "", ""]
        if i < len(abl["beta"]):
            b = abl["beta"][i]
            left = [f"{b['beta']:g}", _mm(b["mean_deviation_m"], True),
                    _paper(PAPER_BETA_DEVIATION_M, b["beta"]), _rate(b["success_rate"])]
        right = ["", "", "", "", "", "", "", ""]
        if i < len(abl["gamma"]):
            g = abl["gamma"][i]
            right = [f"{g['gamma']:g}", f"{g.get('filter_gamma', g['gamma']):.3g}",
                     _mm(g["cbf_phase_dev_m"], True), _paper(PAPER_GAMMA_MARGIN_M, g["gamma"]),
                     _mm(g["min_safe_margin_m"]), f"{100 * g['cbf_step_fraction']:.0f} %",
                     _rate(g["success_rate"]),
                     f"{_rate(g['collision_rate'])} ({g['collision_steps']})"]
        lines.append("| " + " | ".join(left + right) + " |")
    lines += ["", *_gain_summary(abl)]
    if "wall_time_s" in meta:
        lines += ["", f"Wall time: {meta['wall_time_s']:.1f} s for {meta['episodes_run']} "
                      "episodes."]
    return "\n".join(lines) + "\n"


def _zone_patch(zone: dict[str, Any]) -> Any:
    """Top-view (x, y) outline of a zone as a matplotlib patch (metres -> mm)."""
    # (here, not at the top: start-up time, matplotlib, PIL load on first use)
    from matplotlib.patches import Circle, Polygon

    style = {"facecolor": (0.9, 0.1, 0.1, 0.25), "edgecolor": (0.8, 0.0, 0.0), "lw": 1.2}
    c = np.asarray(zone["center"], dtype=float)
    if zone["type"] == "sphere":
        return Circle((1e3 * c[0], 1e3 * c[1]), 1e3 * zone["radius"], **style, label="no-go zone")
    axis = np.asarray(zone["axis"], dtype=float)
    axis /= np.linalg.norm(axis)
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    phi = np.linspace(0.0, 2 * np.pi, 64)
    ring = zone["radius"] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    h = 0.5 * zone["length"] * axis
    pts = np.concatenate((c + h + ring, c - h + ring))[:, :2] * 1e3
    hull = ConvexHull(pts)
    return Polygon(pts[hull.vertices], closed=True, **style, label="no-go zone")


def shade_runs(ax: Any, flags: Sequence[bool], first_step: int = 1) -> None:
    """Shade on ``ax`` each run of consecutive true ``flags`` (entry ``i`` is step
    ``first_step + i``): the steps where the safety filter intervened."""
    labelled = False
    i = 0
    while i < len(flags):
        if flags[i]:
            j = i
            while j + 1 < len(flags) and flags[j + 1]:
                j += 1
            ax.axvspan(first_step + i - 0.5, first_step + j + 0.5, color=(1.0, 0.6, 0.1),
                       alpha=0.25, lw=0, label=None if labelled else "CBF active")
            labelled = True
            i = j + 1
        else:
            i += 1


def plot_trajectory(result: dict[str, Any], png: Path | str) -> None:
    """Figure (c): the reference path, the CLF + CBF trajectory round the zone (top view), and
    the safe margin along the episode with the CBF-active steps shaded."""
    # (here, not at the top: start-up time, matplotlib, PIL load on first use)
    import matplotlib

    matplotlib.use("Agg")
    # (start-up time, as above)
    import matplotlib.pyplot as plt

    tr = result["trajectory"]
    ref = np.asarray(tr["reference"]) * 1e3
    cbf = tr["clf_cbf"]
    tip = np.asarray(cbf["tip"]) * 1e3
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(7.5, 8.0),
                                 gridspec_kw={"height_ratios": [2.2, 1.0]})
    for zone in tr["zones"]:
        ax.add_patch(_zone_patch(zone))
    ax.plot(ref[:, 0], ref[:, 1], "--", color="0.35", lw=1.2, label="reference path")
    ax.plot(tip[:, 0], tip[:, 1], "-", color="tab:blue", lw=1.8, label="CLF + CBF")
    iv = np.asarray(cbf["intervened"], dtype=bool)
    if iv.any():
        ax.plot(tip[1:][iv, 0], tip[1:][iv, 1], ".", color="tab:orange", ms=5,
                label="CBF active")
    ax.plot(*ref[0, :2], "o", color="tab:green", label="start")
    ax.plot(*ref[-1, :2], "s", color="k", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{tr['path'].capitalize()} path, top view (seed {tr['seed']}, "
                 f"beta {tr['beta']:g}, gamma {tr['gamma']:g})")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    margin = np.asarray([np.nan if m is None else m for m in cbf["safe_margin"]], float) * 1e3
    steps = np.arange(1, margin.size + 1)
    shade_runs(bx, list(iv))
    bx.plot(steps, margin, "-", color="tab:blue", lw=1.5, label="safe margin (tip)")
    bx.axhline(0.0, color="tab:red", lw=1.0, label="zone boundary")
    bx.set_xlabel("step (0.1 s)")
    bx.set_ylabel("safe margin (mm)")
    bx.set_xlim(0.5, margin.size + 0.5)
    finite = margin[np.isfinite(margin)]
    if finite.size and finite.max() > MARGIN_CLIP_MM:
        low = min(-0.5, float(finite.min()) - 0.5)
        bx.set_ylim(low, MARGIN_CLIP_MM)
        bx.set_ylabel(f"safe margin (mm, clipped at {MARGIN_CLIP_MM:g})")
    bx.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def plot_ablation(result: dict[str, Any], png: Path | str) -> None:
    """Two panels: beta -> average tracking deviation, gamma -> average safe margin (mm), with
    the std of the per-episode means as error bars; gammas with collisions are marked."""
    # (here, not at the top: start-up time, matplotlib, PIL load on first use)
    import matplotlib

    matplotlib.use("Agg")
    # (start-up time, as above)
    import matplotlib.pyplot as plt

    abl = result["ablation"]

    def series(rows: list[dict[str, Any]], gain: str, key: str) -> tuple[np.ndarray, ...]:
        x = np.array([r[gain] for r in rows], dtype=float)
        m = np.array([np.nan if r[key]["mean"] is None else r[key]["mean"] for r in rows]) * 1e3
        s = np.array([np.nan if r[key]["std"] is None else r[key]["std"] for r in rows]) * 1e3
        return x, m, s

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.0, 4.0))
    x, m, s = series(abl["beta"], "beta", "mean_deviation_m")
    ax.errorbar(x, m, yerr=s, fmt="o-", capsize=4, color="tab:blue")
    ax.set_xlabel("CLF gain beta (1/s)")
    ax.set_ylabel("avg. tracking deviation (mm)")
    ax.set_title(f"CLF only, {abl['path']} path")
    x, m, s = series(abl["gamma"], "gamma", "cbf_phase_dev_m")
    bx.errorbar(x, m, yerr=s, fmt="o-", capsize=4, color="tab:orange")
    hit = np.array([r["collision_rate"] > 0 for r in abl["gamma"]])
    if hit.any():
        bx.plot(x[hit], m[hit], "x", color="tab:red", ms=10, mew=2,
                label="collisions (see table)")
        bx.legend(loc="best", fontsize=8)
    bx.axhline(0.0, color="0.5", lw=0.8)
    bx.set_xlabel("CBF gain gamma (1/s)")
    bx.set_ylabel("avg. safe margin on CBF steps (mm)")
    bx.set_title(f"CLF + CBF, sampled_data={abl['sampled_data']!r}")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
