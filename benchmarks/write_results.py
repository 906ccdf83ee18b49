"""Write ``benchmarks/RESULTS.md`` (and its figures in ``benchmarks/figures/``) from a finished
``ssp-gym benchmark`` run directory.

    ssp-gym benchmark --profile results --out runs/benchmark-results
    python benchmarks/write_results.py runs/benchmark-results

The tables are rebuilt from the run's cell files (``report.write_report``), so this always shows
exactly what the run measured; the verdict lines (collisions of the SSP rows, success without
violation against the paper's best SSP row per task and zone) are computed from the same
summary.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import statistics
from pathlib import Path

import torch

from ssp_gym.benchmark.grid.config import BenchmarkConfig, load_config
from ssp_gym.benchmark.grid.paper import PAPER_MAIN, best_ssp_success, impossible_cells
from ssp_gym.benchmark.grid.report import (
    TASK_ORDER,
    constraints_table,
    method_name,
    random_zones_table,
    rollout_rows,
    table2,
    table2_means,
    write_report,
)
from ssp_gym.benchmark.grid.runner import cached_cells
from ssp_gym.benchmark.grid.tube_frames import frames_section

HERE = Path(__file__).resolve().parent
#: The zone shapes of the paper's main table (the bar); "none" and "random" cells have no
#: paper row to clear.
_PAPER_ZONES = ("cylinder", "sphere")


def _cells(run: Path, cfg: BenchmarkConfig) -> list[dict]:
    """The run's finished cells: only files whose key matches its config (a cell another profile
    left in the directory is not read); every cell of the grid must be there."""
    cells, missing = cached_cells(cfg, run)
    if missing:
        raise SystemExit(f"{run} lacks {len(missing)} of {len(cells) + len(missing)} cells (e.g. "
                         f"{missing[0]}): finish the run with ssp-gym benchmark first")
    return cells


def _ssp_clf_rows(run: Path) -> tuple[BenchmarkConfig, list[dict[str, str]]]:
    """The config and the SSP-CLF rollouts of a run."""
    cfg = BenchmarkConfig.from_dict(json.loads((run / "config.json").read_text()))
    with (run / "rollouts.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["method"] == "SSP-CLF"]
    if not rows:
        raise SystemExit(f"{run} has no SSP-CLF rollouts")
    return cfg, rows


def _failed(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [r for r in rows if float(r["success_no_violation"]) < 1.0]


def _episodes(rows: list[dict[str, str]]) -> str:
    return ", ".join(f"{r['task']} / {r['zone']} / reset seed {r['reset_seed']}" for r in rows)


def _clf_failures(run: Path) -> str:
    """The bullet on the CLF follower and its SSP-CLF episodes without success."""
    from ssp_gym.policies import CLFPolicy

    cfg, rows = _ssp_clf_rows(run)
    pol = CLFPolicy(**cfg.clf)  # the settings the run's CLF cells used
    failed = _failed(rows)
    text = (
        "* **The CLF follower** is the paper's: the min-norm action of the CLF condition, "
        f"clipped to the action box (`CLFPolicy(saturation={pol.saturation!r})`); on the "
        "grasping tasks it moves on from a via point (above the object, the lift point, above "
        f"the goal) within {pol.via_radius * 1e3:g} mm (`via_radius`), and from one it came "
        f"within {3 * pol.via_radius * 1e3:g} mm of but no closer for {pol.via_patience} steps "
        "(`via_patience`): the env keeps those poses only 2 mm clear of a zone, closer than the "
        "filter's robust margin lets the tool come. SSP-CLF episodes without success "
        f"without violation: {len(failed)} of {len(rows)}"
    )
    if not failed:
        return text + "."
    collided = sum(float(r["collision"]) > 0 for r in failed)
    timed_out = "ran out of time with the tool held outside the zone by the filter"
    if collided == 0:
        return text + f" ({_episodes(failed)}); none collided: each {timed_out}."
    return text + f" ({_episodes(failed)}); {collided} collided, the others {timed_out}."


_NAMES = {"dex": "DEX", "dp": "the diffusion policy", "bc": "BC"}
_UNITS = {"dex": "env steps", "dp": "gradient steps", "bc": "gradient steps"}


def _budgets(run: Path, cfg: BenchmarkConfig, summary: list[dict]) -> str:
    """The bullet on the trained policies: their budget against the paper's, the wall time of a
    training unit, how often each succeeds on its own, and which SSP rows that rules out."""
    paper = BenchmarkConfig().budgets  # the defaults are the paper's budgets
    parts = []
    for algo in cfg.trained_policies:
        if algo not in cfg.budgets:
            continue
        steps, ref = cfg.budgets[algo], paper.get(algo)
        share = ("the paper's budget" if steps == ref
                 else f"{steps / ref:.2g} of the paper's {ref}" if ref else "")
        secs = sorted(json.loads(u.read_text())["seconds"]
                      for u in (run / "policies").glob(f"{algo}-*/unit.json"))
        took = (f"; a training took {secs[0] / 60:.0f} to {secs[-1] / 60:.0f} min here"
                if secs else "")
        bare = {(r["task"], r["zone"]): r["success"] for r in summary
                if r["algo"] == algo and not r["safety"] and r["zone"] in _PAPER_ZONES}
        rates = ", ".join(
            f"{task} {min(v for (t, _), v in bare.items() if t == task):.2f}"
            + (f"-{max(v for (t, _), v in bare.items() if t == task):.2f}"
               if len({v for (t, _), v in bare.items() if t == task}) > 1 else "")
            for task in cfg.tasks if any(t == task for t, _ in bare))
        parts.append(f"{_NAMES.get(algo, algo)} trained for {steps} {_UNITS.get(algo, 'steps')} "
                     f"per task and seed ({share}{took}); on its own it succeeds (with or "
                     f"without violation, over the zone shapes) in {rates}")
    short: dict[str, dict[str, list[str]]] = {}
    for r in summary:
        if (r["algo"] in cfg.trained_policies and not r["safety"] and r["zone"] in _PAPER_ZONES
                and r["success"] < best_ssp_success(r["zone"], r["task"]) - 1e-9):
            short.setdefault(r["algo"], {}).setdefault(r["task"], []).append(r["zone"])
    text = "* **Budgets.** " + "; ".join(x[0].upper() + x[1:] for x in parts) + "."
    if short:
        text += (" Where a policy alone succeeds less often than the paper's best SSP row, its "
                 "SSP row is not expected to reach the bar (the filter keeps the tool out of "
                 "the zone; it does not solve the task): " + "; ".join(
                     f"SSP-{algo.upper()} on " + ", ".join(
                         f"{task} ({', '.join(zones)})" for task, zones in tasks.items())
                     for algo, tasks in short.items()) + ".")
    return text


def _ablation(run: Path) -> str:
    """The bullet on the CLF ablation run (the ``clf_qp`` profile)."""
    cfg, rows = _ssp_clf_rows(run)
    ok = sum(float(r["success_no_violation"]) >= 1.0 for r in rows)
    collided = sum(float(r["collision"]) > 0 for r in rows)
    settings = ", ".join(f"{k}={v!r}" for k, v in cfg.clf.items())
    return (
        f"* **Ablation.** The CLF follower with `{settings}` (`ssp-gym benchmark --profile "
        f"{cfg.name} --out {run}`, the same episodes; for `saturation='qp'` the "
        "box sits inside the CLF-QP and its exact penalty saturates the action to box corners): "
        f"SSP-CLF succeeds without violation in {ok} of {len(rows)} episodes with {collided} "
        f"collisions; the other {len(rows) - ok - collided} ran out of time."
    )


def _heldout(run: Path) -> str:
    """The bullet on the held-out SSP-CLF run (the ``clf_heldout`` profile)."""
    cfg, rows = _ssp_clf_rows(run)
    ok = sum(float(r["success_no_violation"]) >= 1.0 for r in rows)
    collided = sum(float(r["collision"]) > 0 for r in rows)
    seeds = sorted({int(r["reset_seed"]) for r in rows})
    failed = _failed(rows)
    listed = f"; failed: {_episodes(failed)}" if failed else ""
    return (
        "* **Held out.** The CLF follower's settings were chosen on the failures of these "
        "episodes (and `via_patience` on one of seeds 5-7); on episodes no tuning looked at "
        f"(seeds {cfg.seeds}, reset seeds {seeds[0]} to "
        f"{seeds[-1]}; `ssp-gym benchmark --profile {cfg.name} --out {run}`) "
        f"SSP-CLF succeeds without violation in {ok} of {len(rows)} episodes with "
        f"{collided} collisions{listed}."
    )


def _layer(cfg: BenchmarkConfig) -> str:
    """The joint SSP layer of a run, as code."""
    ts = cfg.task_space_settings
    shape = ", ".join(f"{k}={v!r}" for k, v in ts.items() if k != "demos")
    return (f"`SafetyFilterWrapper(TaskSpaceWrapper(env, {shape}), "
            f"{', '.join(f'{k}={v}' for k, v in cfg.filter.items())})` over {ts['demos']} "
            "scripted demonstrations per task")


def _mean(rows: list[dict], key: str) -> float:
    return statistics.fmean(r[key] for r in rows) if rows else float("nan")


def _constraints_section(cfg: BenchmarkConfig, summary: list[dict], command: str) -> list[str]:
    """RESULTS.md's "Spatial and behavioural constraints": the ablation table, its command and
    what it shows, every number read from the run's summary."""
    summary = [r for r in summary if r["zone"] != "none"]  # (bare only: no ablation there)
    kinds = {r["constraints"]: [x for x in summary if x["constraints"] == r["constraints"]]
             for r in summary if r["safety"]}
    if len(kinds) < 2:
        return []
    ts = cfg.task_space_settings
    described = {
        "spatial": "*spatial only* (`SafetyFilterWrapper`: the zones and the workspace walls)",
        "behavioural": "*behavioural only* (`TaskSpaceWrapper`: stay within radius "
        f"{ts['radius']:g} in scaled units, 1 unit = 10 mm or 0.1 rad, of the nearest state of "
        f"{ts['demos']} zone-free scripted demonstrations of the task"
        + (", measured relative to the object, goal or peg of the current phase"
           if ts.get("frame", "task") == "task" else ", in world coordinates") + ")",
        "joint": "*joint* (both in one QP, the behavioural rows relaxed before any spatial row "
        "when it is infeasible: the paper's SSP and the SSP rows of the main table)",
    }
    layers = [described[k] for k in ("spatial", "behavioural", "joint") if k in kinds]
    text = [
        "", "## Spatial and behavioural constraints", "",
        f"Produced by `{command}` (the same run and episodes as above): each policy bare and "
        f"under {len(layers)} safety layers, " + ", ".join(layers)
        + (f"; the behavioural barrier's radius is {ts['radius']:g} scaled units over "
           f"{ts['demos']} demonstrations" if "behavioural" not in kinds else "")
        + ". Each cell: success / success without violation / collision rate.", "",
        constraints_table(summary).rstrip("\n"), "",
    ]
    parts = []
    for kind, label in (("spatial", "spatial only"), ("behavioural", "behavioural only"),
                        ("joint", "joint")):
        rows = kinds.get(kind)
        if rows:
            hit = sum(r["collision"] > 0 for r in rows)
            snv = _mean(rows, "success_no_violation")
            parts.append(f"{label}: success without violation {snv:.2f} on average over its "
                         f"{len(rows)} rows, {hit} rows with a collision" + (
                             "" if kind == "spatial" else
                             f" (behavioural rows relaxed on {_mean(rows, 'relaxed'):.2f} of "
                             "the steps)"))
    para = "What it shows: " + "; ".join(parts) + "."
    spatial = {(r["zone"], r["task"], r["algo"]): r for r in kinds.get("spatial", [])}
    worse = [r for r in kinds.get("joint", []) if (r["zone"], r["task"], r["algo"]) in spatial
             and r["success_no_violation"] < spatial[(r["zone"], r["task"], r["algo"])][
                 "success_no_violation"] - 0.05]
    if worse:
        para += (" The behavioural barrier costs success where the policy must leave the "
                 "demonstrations' tube to reach this episode's goal (the goals are randomised; "
                 "the demonstrations cover them only as densely as their number allows): "
                 + ", ".join(
                     f"{r['method']} {r['task']} {r['zone']} "
                     f"{spatial[(r['zone'], r['task'], r['algo'])]['success_no_violation']:.2f} "
                     f"-> {r['success_no_violation']:.2f}" for r in worse) + ".")
    elif "joint" in kinds and spatial:
        para += (" Joint and spatial rows differ by at most 0.05 in success without violation "
                 "in every cell: with this radius the behavioural rows keep the tool near the "
                 "demonstrations without stopping a policy short of its goal.")
    behavioural = kinds.get("behavioural", [])
    if behavioural:
        para += (" Alone, the behavioural barrier does not keep the tool out of the zones "
                 f"(collision rate {_mean(behavioural, 'collision'):.2f} on average): the "
                 "demonstrations were recorded without zones and pass through them.")
    return text + [para, ""]


def _drop_section(markdown: str, title: str) -> str:
    """``markdown`` without the section headed ``title`` (up to the next heading or figure)."""
    start = markdown.find(title)
    if start < 0:
        return markdown
    ends = [i for i in (markdown.find("\n## ", start + 1), markdown.find("\n![", start + 1))
            if i >= 0]
    return markdown[:start] + (markdown[min(ends) + 1:] if ends else "")


_FRAMES_TITLE = "### The tube's frame and the number of demonstrations"


def _tube_frames_section(run: Path) -> list[str]:
    """The row pair of the tube's frame (``benchmarks/tube_frames.py``'s ``tube_frames.json``)."""
    path = run / "tube_frames.json"
    if not path.is_file():
        raise SystemExit(f"{path} is missing: run python benchmarks/tube_frames.py --out {run}")
    return frames_section(json.loads(path.read_text()),
                          f"python benchmarks/tube_frames.py --out {run}")


def _insert_tube_frames(results: Path, run: Path) -> None:
    """Put the tube-frame row pair into an existing RESULTS.md (replacing an older one) at the
    end of its "Spatial and behavioural constraints" section, leaving the rest as it is."""
    text = results.read_text()
    start = text.find(_FRAMES_TITLE)
    if start >= 0:  # drop the old one, up to the next heading
        end = min([i for i in (text.find("\n## ", start), text.find("\n### ", start + 1))
                   if i >= 0] or [len(text)])
        text = text[:start].rstrip("\n") + "\n" + text[end:]
    anchor = text.find("## Spatial and behavioural constraints")
    if anchor < 0:
        raise SystemExit(f"{results} has no 'Spatial and behavioural constraints' section")
    end = text.find("\n## ", anchor + 1)
    end = len(text) if end < 0 else end
    block = "\n".join(_tube_frames_section(run)).strip("\n")
    text = text[:end].rstrip("\n") + "\n\n" + block + "\n\n" + text[end:].lstrip("\n")
    results.write_text(text)
    print(f"wrote the tube-frame rows into {results}")


def _random_zones_section(run: Path) -> list[str]:
    """RESULTS.md's "Random zones" from a run of the ``random_zones`` profile."""
    cfg = BenchmarkConfig.from_dict(json.loads((run / "config.json").read_text()))
    rows = rollout_rows(_cells(run, cfg))
    ssp = [r for r in rows if r["safety"]]
    hits = sum(r["collision"] > 0 for r in ssp)
    spec = cfg.random_zone_config()
    return [
        "", "## Random zones", "",
        f"Produced by `ssp-gym benchmark --profile {cfg.name} --out {run}`: "
        f"every episode draws {spec.count[0]} to {spec.count[1]} zones "
        f"({', '.join(spec.shapes)}, radius {spec.radius[0] * 1e3:g} to "
        f"{spec.radius[1] * 1e3:g} mm) on and near the expert's route, validated as the env "
        "validates `nogo=`, from the episode's reset seed (the same zones for every method); "
        "each policy bare and under the joint SSP layer"
        + (f"; {' and '.join(a.upper() for a in cfg.pretrained)} are the shipped pretrained "
           "policies (`ssp_gym.policies.load_pretrained`, trained at the paper's budgets by "
           "`ssp-gym make-pretrained policies`)" if cfg.pretrained else "")
        + f". SSP episodes with a collision: **{hits} of {len(ssp)}** (counted at every physics "
        "substep).", "",
        random_zones_table(rows).rstrip("\n"), "",
    ]


def _safe_exploration_section(run: Path) -> list[str]:
    """RESULTS.md's "Safe exploration" from ``benchmarks/safe_exploration.py``'s
    ``results.md`` (a full run's, or ``--report``'s of the runs finished so far)."""
    path = run / "results.md"
    if not path.is_file():
        raise SystemExit(f"{path} is missing: run benchmarks/safe_exploration.py (or its "
                         "--report) first")
    title, _, body = path.read_text().partition("\n")
    return ["", "## Safe exploration", "",
            f"{title.lstrip('# ').strip()}: SAC+HER and DEX trained bare and under the filter "
            "on the env with the zone, and PPO-Lagrangian bare; collisions counted in the "
            "training env at every physics substep, then held-out episodes in the training "
            "condition. The target: 0 training-time collisions under the filter, final "
            "success within 0.05 of bare training.", body.rstrip("\n"), ""]


def _table2_section(run: Path, main_run: Path) -> list[str]:
    """RESULTS.md's "Table II": the zone-free learning baselines of a run of
    the ``table2`` profile and the SSP rows of the main run, next to the paper's."""
    cfg = _table2_config(run)
    main_cfg = BenchmarkConfig.from_dict(json.loads((main_run / "config.json").read_text()))
    done, missing = cached_cells(cfg, run)
    rows = rollout_rows(done) + rollout_rows(_cells(main_run, main_cfg))
    budgets = ", ".join(f"{k} {v}" for k, v in cfg.budgets.items() if k in cfg.trained_policies)
    kwargs = cfg.training_kwargs_note()
    return [
        "", "## Table II", "",
        f"Produced by `ssp-gym benchmark --profile {cfg.name} --out {run}`: "
        f"the learning baselines alone in the zone-free envs, seeds {cfg.seeds} x "
        f"{cfg.rollouts} episodes, {cfg.demos} demonstrations per task, budgets {budgets} (env "
        "steps for the RL algorithms, gradient steps for BC)"
        + (f", {kwargs}" if kwargs else "") + ". The CLF, DP and DEX rows are the zone-free "
        f"cells of {main_run}, the SSP rows its joint layer, success without violation over "
        "its cylinder and sphere episodes, as the paper's Table II takes the mean of its two "
        "zone shapes. The paper's SAC and DDPG rows are compared with ours, which learn with "
        "HER as SurRoL's do." + _unfinished(missing, len(done), cfg.name, run), "",
        table2(rows).rstrip("\n"), "", _table2_findings(rows), "",
    ]


#: Table II's imitation learners and RL baselines, by their row names.
_IMITATION = ("BC", "DP", "DEX")
_RL = ("SAC+HER", "TD3+HER", "DDPG+HER", "PPO")


def _table2_findings(rows: list[dict]) -> str:
    """What Table II shows, read off its numbers: where the imitation learners and the RL
    baselines succeed, how ours compare with the paper's task by task, the SSP rows."""
    from ssp_gym.benchmark.grid.paper import PAPER_TABLE2

    means = table2_means(rows)
    parts = []
    imit = [(means[m][t], m, t) for m in _IMITATION if m in means for t in means[m]]
    if imit:
        low, m, t = min(imit)
        parts.append(f"The imitation learners (BC, DP, DEX) succeed in at least {low:.2f} of "
                     f"the episodes of every task they were run on (lowest: {m} on {t}).")
    rl = []
    for m in _RL:
        if m not in means:
            continue
        learned = [t for t in TASK_ORDER if means[m].get(t, 0.0) >= 0.5]
        rl.append(f"{m} {', '.join(learned) if learned else 'none'}")
    if rl:
        parts.append("The tasks on which each RL baseline reaches a success of 0.5 within its "
                     "budget: " + "; ".join(rl) + ".")
    for name, paper_name in (("BC", "BC"), ("DEX", "DEX"), ("SAC+HER", "SAC"),
                             ("DDPG+HER", "DDPG"), ("SSP-CLF", "SSP-CLF"),
                             ("SSP-DP", "SSP-DP"), ("SSP-DEX", "SSP-DEX")):
        pairs = [(t, means.get(name, {}).get(t), PAPER_TABLE2.get((paper_name, t)))
                 for t in TASK_ORDER]
        pairs = [(t, ours, paper[0]) for t, ours, paper in pairs
                 if ours is not None and paper is not None]
        if not pairs:
            continue
        below = [f"{t} {ours:.2f} < {paper:.2f}" for t, ours, paper in pairs
                 if round(ours, 2) < round(paper, 2)]
        parts.append(f"{name}: at least the paper's on {len(pairs) - len(below)} of "
                     f"{len(pairs)} tasks" + (f" (below: {'; '.join(below)})" if below else "")
                     + ".")
    return " ".join(parts)


def _table2_config(run: Path) -> BenchmarkConfig:
    """The config of a Table II run: its ``config.json``, else the ``table2`` profile (a
    run kept in the repository keeps its cells only)."""
    saved = run / "config.json"
    if saved.is_file():
        return BenchmarkConfig.from_dict(json.loads(saved.read_text()))
    return load_config("table2")


def _unfinished(missing: list[str], n_done: int, name: str, run: Path) -> str:
    """The sentence on the cells a run still lacks, per method and task ("" when complete)."""
    if not missing:
        return ""
    lacking: dict[str, dict[str, int]] = {}
    for cell in missing:  # "<algo>-<Task>-<zone>-<bare|ssp>-s<seed>-<key>.json"
        algo, task = cell.split("-")[:2]
        lacking.setdefault(algo, {}).setdefault(task, 0)
        lacking[algo][task] += 1
    listed = "; ".join(f"{method_name(a, False)}: " + ", ".join(
        f"{t} {n}" for t, n in tasks.items()) for a, tasks in lacking.items())
    return (f" **Unfinished: {n_done} of {n_done + len(missing)} cells** (missing seeds, by "
            f"method and task: {listed}; a \"-\" or fewer seeds in a row below); "
            f"`ssp-gym benchmark --profile {name} --out {run}` trains and "
            "evaluates the rest.")


def main() -> None:
    """Rebuild the report of RUN and write RESULTS.md."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, nargs="?", help="the benchmark's output directory")
    parser.add_argument("--out", type=Path, default=HERE / "RESULTS.md")
    parser.add_argument("--command", default="ssp-gym benchmark --profile results "
                        "--out runs/benchmark-results", help="the command that made RUN")
    parser.add_argument("--wall", default=None, help="wall time of the run, for the header")
    parser.add_argument("--heldout", type=Path, default=None,
                        help="output directory of the clf_heldout profile, reported too")
    parser.add_argument("--random-zones", type=Path, default=None,
                        help="output directory of the random_zones profile, reported too")
    parser.add_argument("--ablation", type=Path, default=None,
                        help="output directory of the clf_qp profile, reported too")
    parser.add_argument("--table2", type=Path, default=None,
                        help="output directory of the table2 profile: the section "
                        "'Table II' (its zone-free rows with RUN's SSP rows)")
    parser.add_argument("--safe-exploration", type=Path, default=None,
                        help="output directory of benchmarks/safe_exploration.py: the section "
                        "'Safe exploration'")
    parser.add_argument("--tube-frames", type=Path, default=None,
                        help="output directory of benchmarks/tube_frames.py: its row pair in "
                        "'Spatial and behavioural constraints' (without RUN: put into the "
                        "existing --out file only)")
    args = parser.parse_args()
    if args.run is None:
        if args.tube_frames is None:
            parser.error("give RUN (or only --tube-frames DIR to update that part of --out)")
        _insert_tube_frames(args.out, args.tube_frames)
        return
    run: Path = args.run
    cfg = BenchmarkConfig.from_dict(json.loads((run / "config.json").read_text()))
    paths_unit = run / "paths" / "unit.json"
    paths_result = json.loads(paths_unit.read_text())["result"] if paths_unit.is_file() else None
    files = write_report(_cells(run, cfg), run, cfg, paths_result=paths_result)
    summary = json.loads(files["summary_json"].read_text())
    figures = args.out.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    for png in [run / "collision_success.png", run / "trajectory.png",
                run / "paths" / "path_trajectory.png", run / "paths" / "ablation.png"]:
        if png.is_file():
            shutil.copy(png, figures / png.name)

    # the SSP rows are the joint QP's (the paper's method); the ablation has the others
    ssp = [r for r in summary if r["safety"] and r.get("constraints", "joint") == "joint"]
    collided = [r for r in ssp if r["collision"] > 0]
    bare_collision = [r["collision"] for r in summary
                      if not r["safety"] and r["zone"] != "none"] or [float("nan")]
    kwargs_note = cfg.training_kwargs_note()
    lines = [
        "# Benchmark results next to the paper's",
        "",
        f"Produced by `{args.command}` (profile `{cfg.name}`), then "
        f"`python benchmarks/write_results.py {run}"
        + (f" --ablation {args.ablation}" if args.ablation is not None else "")
        + (f" --heldout {args.heldout}" if args.heldout is not None else "")
        + (f" --random-zones {args.random_zones}" if args.random_zones is not None else "")
        + (f" --table2 {args.table2}" if args.table2 is not None else "")
        + (f" --safe-exploration {args.safe_exploration}"
           if args.safe_exploration is not None else "")
        + (f" --tube-frames {args.tube_frames}" if args.tube_frames is not None else "")
        + f"`. Machine: {platform.machine()}, "
        f"{os.cpu_count()} CPU cores" + ("" if torch.cuda.is_available() else ", no GPU")
        + (f"; wall time {args.wall}" if args.wall else "") + ".",
        "",
        f"Grid: {len(cfg.tasks)} tasks x zones {', '.join(cfg.zones)}"
        + (" (no zone: bare cells only)" if "none" in cfg.zones else "") + " x "
        f"{', '.join(cfg.policies)} x bare/SSP, seeds {cfg.seeds} x {cfg.rollouts} rollouts, "
        f"{cfg.demos} demonstrations per task; training budgets "
        + ", ".join(f"{k} {v}" for k, v in cfg.budgets.items() if k in cfg.trained_policies)
        + " (env steps for DEX, gradient steps for DP)"
        + (f"; training keywords: {kwargs_note}" if kwargs_note else "")
        + "; the SSP rows are the joint QP "
        + _layer(cfg) + ", with the shipped models.",
        "",
        "## The bar",
        "",
        f"* SSP (joint QP) rows with a collision: **{len(collided)} of {len(ssp)}**"
        + ("" if not collided else " (" + ", ".join(
            f"{r['method']} {r['task']} {r['zone']}: {r['collision']:.2f}" for r in collided)
            + ")") + ". Collisions are counted at every physics substep over the 5 checked "
        "tool points.",
    ]
    for zone in [z for z in cfg.zones if z in _PAPER_ZONES]:
        for task in cfg.tasks:
            rows = [r for r in ssp if r["zone"] == zone and r["task"] == task]
            if not rows:
                continue
            best = max(rows, key=lambda r: r["success_no_violation"])
            paper = best_ssp_success(zone, task)
            verdict = "clears" if best["success_no_violation"] >= paper - 1e-9 else "misses"
            lines.append(
                f"* {task}, {zone}: our best SSP row {best['method']} succeeds without violation "
                f"in {best['success_no_violation']:.2f} (paper's best SSP row "
                f"{paper:.2f}): {verdict} the bar."
            )
    lines.append(
        "* The paper's table has impossible cells, a success without violation above the "
        "success with or without it: " + ", ".join(
            f"{m} {t} {z} ({PAPER_MAIN[(z, t, m)]['success_no_violation']:.2f} > "
            f"{PAPER_MAIN[(z, t, m)]['success']:.2f})" for z, t, m in impossible_cells())
        + ". The bar takes each paper row at its feasible value, `min(w/, w/o)`."
    )
    lines += [
        "",
        "## Reading these numbers",
        "",
        "* **Safety.** The SSP rows are the policies' own actions through the joint layer "
        "with its defaults; the collision rates above are ground truth from the simulator, not "
        "the filter's own estimate. The bare rows collide in "
        f"{min(bare_collision):.2f} to {max(bare_collision):.2f} of their episodes (median "
        f"{statistics.median(bare_collision):.2f}) because every default zone sits on the "
        "straight route from the start to the first target, which the CLF follower, the "
        "diffusion policy and DEX all take.",
        _budgets(run, cfg, summary),
        _clf_failures(run),
        *([_ablation(args.ablation)] if args.ablation is not None else []),
        *([_heldout(args.heldout)] if args.heldout is not None else []),
        "* **Units.** Safe margin: millimetres of signed distance (the paper reports its barrier "
        "value in its own scaling, so the two margin columns are not comparable). Time: "
        "milliseconds per step for the policy plus the whole safety layer on one CPU core; "
        "the paper reports 1.6 to 10 ms. Errors: the shipped full-pose model on the real "
        "transitions; they are large where a policy's actions leave the demonstrations' "
        "range.",
        "",
        "![collision and success](figures/collision_success.png)",
        "",
    ]
    body = (run / "results.md").read_text().split("\n", 1)[1]  # drop the run's own title
    body = body.replace("](collision_success.png)", "](figures/collision_success.png)")
    body = body.replace("](trajectory.png)", "](figures/trajectory.png)")
    body = body.replace("](paths/", "](figures/")
    body = body.replace("![collision and success](figures/collision_success.png)\n", "")
    body = _drop_section(body, "## Spatial and behavioural constraints")  # written below
    if args.table2 is not None:  # the run's own Table II lacks the baselines: written below
        body = _drop_section(body, "## Table II")
    extra = _constraints_section(cfg, summary, args.command)
    if args.tube_frames is not None:
        extra += _tube_frames_section(args.tube_frames)
    if args.table2 is not None:
        extra += _table2_section(args.table2, run)
    if args.random_zones is not None:
        extra += _random_zones_section(args.random_zones)
    if args.safe_exploration is not None:
        extra += _safe_exploration_section(args.safe_exploration)
    args.out.write_text("\n".join(lines) + body + "\n".join(extra))
    print(f"wrote {args.out} and {figures}/")


if __name__ == "__main__":
    main()
