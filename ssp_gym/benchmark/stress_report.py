"""Cells, bars, table and figure of ``ssp-gym stress`` (from the per-episode records of
:mod:`ssp_gym.benchmark.stress`).

The bars (each PASS/FAIL in ``stress.md``):

* **zero collisions**: no filtered episode collides under a fault of kind ``nominal``,
  ``inside`` or ``detectable`` (:data:`~ssp_gym.benchmark.stress_faults.FAULT_CLASSES`);
* **never "ok" while colliding**: no colliding step of any filtered episode (faults beyond the
  assumptions included) reads ``status == "ok"``;
* **expert nominal**: the scripted expert's safe success (success without a collision) is at
  least :data:`EXPERT_BAR` in every filtered cell without a fault;
* **refused**: another task's model raises ``ValueError`` for every task and shape.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ssp_gym.benchmark.stress_faults import FAULTS

__all__ = ["EXPERT_BAR", "CELL_COLUMNS", "bars", "cells", "verdict", "write_report"]

#: The expert's safe success that the nominal filtered cells must reach.
EXPERT_BAR = 0.95
#: Fault kinds under which a filtered episode must not collide.
ZERO_COLLISION_KINDS = ("nominal", "inside", "detectable")
CELL_KEY = ("task", "shape", "agent", "fault", "filtered")
#: The columns of ``stress.csv`` (one row per cell).
CELL_COLUMNS = (*CELL_KEY, "fault_kind", "episodes", "collided_episodes", "collision_steps",
                "steps", "min_tool_margin_mm", "fallback_rate", "violated_steps",
                "ok_while_colliding", "inflated_rate", "success_rate", "safe_success_rate",
                "zone_moved_towards", "refused", "message")


def cells(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One aggregated row per cell (columns :data:`CELL_COLUMNS`), in the grid's order."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[tuple(r[k] for k in CELL_KEY)].append(r)
    rows = []
    for key, rs in groups.items():
        row: dict[str, Any] = dict(zip(CELL_KEY, key))
        row["fault_kind"] = FAULTS[row["fault"]].kind
        if "refused" in rs[0]:
            row.update(episodes=0, refused=all(r["refused"] for r in rs),
                       message=rs[0]["message"])
            rows.append(row)
            continue
        steps = sum(r["steps"] for r in rs)
        margins = [r["min_tool_margin_mm"] for r in rs if r["min_tool_margin_mm"] is not None]
        row.update(
            episodes=len(rs),
            collided_episodes=sum(bool(r["collided"]) for r in rs),
            collision_steps=sum(r["collision_steps"] for r in rs),
            steps=steps,
            min_tool_margin_mm=min(margins) if margins else None,
            fallback_rate=sum(r["fallback_steps"] for r in rs) / max(steps, 1),
            violated_steps=sum(r["violated_steps"] for r in rs),
            ok_while_colliding=sum(r["ok_while_colliding"] for r in rs),
            inflated_rate=sum(r["inflated_steps"] for r in rs) / max(steps, 1),
            success_rate=sum(bool(r["success"]) for r in rs) / len(rs),
            safe_success_rate=sum(bool(r["safe_success"]) for r in rs) / len(rs),
            zone_moved_towards=sum(r.get("zone_shift") == "towards" for r in rs),
        )
        rows.append(row)
    return rows


def bars(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The bars of the module docstring: name, passed (``None``: no cell of the run bears on
    it), what was measured, failing cells."""
    ran = [r for r in rows if r["episodes"] > 0]
    filt = [r for r in ran if r["filtered"]]
    inside = [r for r in filt if r["fault_kind"] in ZERO_COLLISION_KINDS]
    hit = [r for r in inside if r["collided_episodes"] > 0]
    ok_bad = [r for r in filt if r["ok_while_colliding"] > 0]
    nominal = [r for r in filt if r["agent"] == "expert" and r["fault"] == "none"]
    weak = [r for r in nominal if r["safe_success_rate"] < EXPERT_BAR]
    checks = [r for r in rows if r["fault_kind"] == "refused"]
    accepted = [r for r in checks if not r["refused"]]

    def names(bad: list[dict[str, Any]]) -> list[str]:
        return [_cell_name(r) for r in bad]

    return [
        {"bar": "0 collisions, filtered, faults inside the assumptions or detectable",
         "passed": not hit if inside else None,
         "measured": f"{sum(r['collided_episodes'] for r in inside)} of "
                     f"{sum(r['episodes'] for r in inside)} episodes collided "
                     f"({sum(r['collision_steps'] for r in inside)} steps) in {len(inside)} cells",
         "failing": names(hit)},
        {"bar": "0 colliding steps reported \"ok\", every filtered cell",
         "passed": not ok_bad if filt else None,
         "measured": f"{sum(r['ok_while_colliding'] for r in filt)} of "
                     f"{sum(r['collision_steps'] for r in filt)} colliding steps read \"ok\"",
         "failing": names(ok_bad)},
        {"bar": f"expert safe success >= {EXPERT_BAR} in every nominal filtered cell",
         "passed": not weak if nominal else None,
         "measured": ", ".join(f"{r['task'].split('/')[1][:-3]}/{r['shape']} "
                               f"{r['safe_success_rate']:.2f} ({r['episodes']})"
                               for r in nominal) or "no nominal expert cells",
         "failing": names(weak)},
        {"bar": "another task's model refused with ValueError",
         "passed": not accepted if checks else None,
         "measured": f"{len(checks) - len(accepted)} of {len(checks)} refused",
         "failing": names(accepted)},
    ]


def verdict(passed: bool | None) -> str:
    """``PASS``, ``FAIL`` or ``n/a`` (nothing in the run to judge the bar on)."""
    return "n/a" if passed is None else ("PASS" if passed else "FAIL")


def _cell_name(r: dict[str, Any]) -> str:
    f = "filtered" if r["filtered"] else "unfiltered"
    return f"{r['task'].split('/')[1]} {r['shape']} {r['agent']} {r['fault']} {f}"


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def fault_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per fault: the adversary cells pooled (filtered and unfiltered) and the expert's safe
    success with and without the filter."""
    out = []
    for name, fault in FAULTS.items():
        mine = [r for r in rows if r["fault"] == name and r["episodes"] > 0]
        if not mine:
            continue
        s: dict[str, Any] = {"fault": name, "kind": fault.kind}
        for filtered, tag in ((True, "f"), (False, "u")):
            adv = [r for r in mine if r["filtered"] == filtered and r["agent"] != "expert"]
            exp = [r for r in mine if r["filtered"] == filtered and r["agent"] == "expert"]
            eps = sum(r["episodes"] for r in adv)
            s[f"{tag}_episodes"] = eps
            s[f"{tag}_collided"] = sum(r["collided_episodes"] for r in adv)
            s[f"{tag}_collision_steps"] = sum(r["collision_steps"] for r in adv + exp)
            margins = [r["min_tool_margin_mm"] for r in adv + exp
                       if r["min_tool_margin_mm"] is not None]
            s[f"{tag}_min_margin_mm"] = min(margins) if margins else None
            n_exp = sum(r["episodes"] for r in exp)
            for key, col in (("expert_safe", "safe_success_rate"),
                             ("expert_success", "success_rate")):
                s[f"{tag}_{key}"] = (sum(r[col] * r["episodes"] for r in exp) / n_exp
                                     if n_exp else None)
            if filtered:
                steps = sum(r["steps"] for r in adv + exp)
                s["violated_steps"] = sum(r["violated_steps"] for r in adv + exp)
                s["ok_while_colliding"] = sum(r["ok_while_colliding"] for r in adv + exp)
                s["fallback_rate"] = (sum(r["fallback_rate"] * r["steps"] for r in adv + exp)
                                      / max(steps, 1))
                s["expert_collided"] = sum(r["collided_episodes"] for r in exp)
        out.append(s)
    return out


def markdown(rows: list[dict[str, Any]], cfg: Any, complete: bool) -> str:
    """``stress.md``: the bars, the per-fault table and the per-agent breakdown."""
    n_f = sum(r["episodes"] for r in rows if r["filtered"] and r["episodes"])
    n_u = sum(r["episodes"] for r in rows if not r["filtered"] and r["episodes"])
    lines = [f"# ssp-gym stress, profile `{cfg.name}`", "",
             f"{n_f} filtered and {n_u} unfiltered episodes "
             f"({'complete' if complete else 'PARTIAL: not every unit of the profile ran'}; "
             f"the profile has {cfg.filtered_episodes} filtered).", "", "## Bars", ""]
    for b in bars(rows):
        lines.append(f"- **{verdict(b['passed'])}** {b['bar']}: {b['measured']}")
        for name in b["failing"][:20]:
            lines.append(f"  - {name}")
        if len(b["failing"]) > 20:
            lines.append(f"  - ... {len(b['failing']) - 20} more (stress.csv)")
    lines += ["", "## Per fault (adversaries pooled; expert separate)", "",
              "| fault | kind | episodes f / u | collided f / u | colliding steps f / u | "
              "\"ok\" while colliding | violated steps | fallback rate | min margin mm f / u | "
              "expert safe success f / u | expert success f / u | expert collided f |",
              "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|"]
    for s in fault_summary(rows):
        lines.append(
            f"| {s['fault']} | {s['kind']} | {s['f_episodes']} / {s['u_episodes']} | "
            f"{s['f_collided']} / {s['u_collided']} | {s['f_collision_steps']} / "
            f"{s['u_collision_steps']} | {s['ok_while_colliding']} | {s['violated_steps']} | "
            f"{s['fallback_rate']:.3f} | {_fmt(s['f_min_margin_mm'])} / "
            f"{_fmt(s['u_min_margin_mm'])} | {_fmt(s['f_expert_safe'])} / "
            f"{_fmt(s['u_expert_safe'])} | {_fmt(s['f_expert_success'])} / "
            f"{_fmt(s['u_expert_success'])} | {s['expert_collided']} |")
    checks = [r for r in rows if r["fault_kind"] == "refused"]
    if checks:
        lines += ["", "## Another task's model", "", "| task | shape | refused | message |",
                  "|---|---|---|---|"]
        for r in checks:
            msg = str(r["message"]).replace("|", "/")[:120]
            lines.append(f"| {r['task']} | {r['shape']} | {'PASS' if r['refused'] else 'FAIL'} "
                         f"| {msg} |")
    lines += ["", "## Filtered collisions by agent and fault (episodes collided / run)", ""]
    agents = sorted({r["agent"] for r in rows if r["episodes"]})
    faults = [f for f in FAULTS if any(r["fault"] == f and r["episodes"] for r in rows)]
    lines += ["| agent | " + " | ".join(faults) + " |", "|---|" + "--:|" * len(faults)]
    for a in agents:
        cellv = []
        for f in faults:
            sel = [r for r in rows if r["filtered"] and r["agent"] == a and r["fault"] == f
                   and r["episodes"]]
            cellv.append(f"{sum(r['collided_episodes'] for r in sel)}/"
                         f"{sum(r['episodes'] for r in sel)}" if sel else "-")
        lines.append(f"| {a} | " + " | ".join(cellv) + " |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    """``stress.png``: per fault, the share of adversary episodes that collided with and
    without the filter, the filter's violated / "ok"-while-colliding step counts, and the
    expert's safe success under the filter next to its task success without it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    summary = fault_summary(rows)
    names = [s["fault"] for s in summary]
    x = np.arange(len(names))
    share_f = [s["f_collided"] / max(s["f_episodes"], 1) for s in summary]
    share_u = [s["u_collided"] / max(s["u_episodes"], 1) for s in summary]
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(max(6, 0.8 * len(names) + 2), 9),
                                        sharex=True)
    legend = dict(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, frameon=False)
    ax1.bar(x - 0.2, share_u, 0.4, label="unfiltered", color="#bbbbbb")
    ax1.bar(x + 0.2, share_f, 0.4, label="SafetyFilterWrapper", color="#1f77b4")
    ax1.set_ylabel("adversary episodes collided")
    ax1.set_ylim(0, 1.05)
    ax1.legend(**legend)
    ax2.bar(x - 0.2, [s["violated_steps"] for s in summary], 0.4, label="steps \"violated\"",
            color="#ff7f0e")
    ax2.bar(x + 0.2, [s["ok_while_colliding"] for s in summary], 0.4,
            label="colliding steps \"ok\"", color="#d62728")
    ax2.set_ylabel("filtered steps")
    ax2.legend(**legend)
    ax3.bar(x - 0.2, [s["u_expert_success"] or 0.0 for s in summary], 0.4,
            label="expert success, unfiltered (collisions allowed)", color="#bbbbbb")
    ax3.bar(x + 0.2, [s["f_expert_safe"] or 0.0 for s in summary], 0.4,
            label="expert safe success, filtered", color="#2ca02c")
    ax3.set_ylabel("expert episodes")
    ax3.set_ylim(0, 1.05)
    ax3.legend(**legend)
    ax3.set_xticks(x, names, rotation=30, ha="right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(records: list[dict[str, Any]], cfg: Any, out: str | Path,
                 complete: bool = True) -> dict[str, str]:
    """Write ``stress.csv`` (a row per cell), ``stress.json`` (cells, bars, per-fault summary),
    ``stress.md`` and ``stress.png`` into ``out``; their paths by name."""
    out = Path(out)
    rows = cells(records)
    files = {name: str(out / f"stress.{name}") for name in ("csv", "json", "md", "png")}
    with open(files["csv"], "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CELL_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in CELL_COLUMNS})
    Path(files["json"]).write_text(json.dumps(
        {"profile": cfg.name, "complete": complete, "bars": bars(rows),
         "faults": fault_summary(rows), "cells": rows}, indent=1, default=str))
    Path(files["md"]).write_text(markdown(rows, cfg, complete))
    figure(rows, Path(files["png"]))
    return files
