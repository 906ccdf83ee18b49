"""The shipped bounds' coverage on *filtered* learned-policy rollouts (README, "Error-bound
coverage of the shipped models", the filtered table).

For every task, policy, safety stack and default zone this rolls out ``--episodes`` episodes
(reset seeds from ``--seed``, used by no calibration source) with
:func:`ssp_gym.benchmark.grid.filtered_coverage.filtered_episodes`, the actions the filter applied
recorded, and measures the per-dimension coverage of the bounds of the model that stack filters
with (:func:`~ssp_gym.benchmark.grid.filtered_coverage.filter_coverage`: the position-only model's
x, y, z for the spatial stack, with the full-pose model's roll, pitch, yaw for the joint one).
Each (policy, stack, zone) is one source, tested as the make-pretrained table is
(``benchmarks/coverage_table.py``: the episodes as the draws, one-sided at 5 %, and all of a
source's (model, dimension) pairs together with Holm's procedure), and for each source the
transitions outside some bound are split by where they sit: at a workspace clip, at the yaw
clip, or at neither (:func:`~ssp_gym.benchmark.grid.filtered_coverage.clip_kinds`).

Policies: the shipped DEX, diffusion policy and BC (:func:`ssp_gym.policies.load_pretrained`)
and SAC+HER from ``--sac-dir`` (``<dir>/sac-<Task>/policy.pt``, as ``ssp-gym train --algo sac
--out <dir>/sac-<Task>`` writes; left out with a note when missing).

Usage::

    python benchmarks/coverage_filtered.py --sac-dir runs --out benchmarks/coverage_filtered.json
    python benchmarks/coverage_filtered.py --table benchmarks/coverage_filtered.json
    python benchmarks/coverage_filtered.py ... --no-domain-rows   # the yaw rows off (ablation)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from coverage_table import table  # noqa: E402  (the make-pretrained table's tests and layout)

from ssp_gym.envs.registration import TASKS as REGISTERED  # noqa: E402

TASKS = tuple(t.name for t in REGISTERED if t.paper)  # the paper's four, from the task table
POLICIES = ("dex", "dp", "bc", "sac")
LABELS = {"dex": "DEX", "dp": "diffusion policy", "bc": "BC", "sac": "SAC+HER"}
STACK_LABELS = {"joint": "joint stack", "spatial": "spatial filter"}


def model_key(env_id: str, stack: str) -> str:
    """The summary entry of the model a stack filters with."""
    return f"{env_id} ({'joint' if stack == 'joint' else 'position'})"


def source_key(policy: str, stack: str, zone: str) -> str:
    return f"{policy}/{stack}/{zone}"


def collect(args: argparse.Namespace) -> dict[str, Any]:
    import gymnasium as gym
    import numpy as np
    import torch

    from ssp_gym.benchmark.grid.config import TASK_SPACE_DEFAULTS
    from ssp_gym.benchmark.grid.filtered_coverage import (
        clip_kinds,
        filter_coverage,
        filtered_episodes,
    )
    from ssp_gym.benchmark.grid.rollout import barrier_demonstrations
    from ssp_gym.data.episodes import episodes_to_transitions
    from ssp_gym.dynamics.pretrained_models import pretrained
    from ssp_gym.policies import load_policy, load_pretrained

    torch.set_num_threads(1)
    summary: dict[str, Any] = {"_meta": {
        "episodes": args.episodes, "seed": args.seed, "domain_rows": not args.no_domain_rows,
        "task_space": dict(TASK_SPACE_DEFAULTS), "missing": {}, "misses": {}}}
    for task in args.tasks:
        env_id = f"SSP/{task}-v0"
        models = (pretrained(env_id), pretrained(env_id, position_only=True))
        demos = list(barrier_demonstrations(env_id, int(TASK_SPACE_DEFAULTS["demos"]),
                                            args.root)) if "joint" in args.stacks else None
        probe = gym.make(env_id)
        for algo in args.policies:
            if algo == "sac":
                path = Path(args.sac_dir) / f"sac-{task}" / "policy.pt"
                if not path.is_file():
                    summary["_meta"]["missing"][f"sac {task}"] = f"no {path}"
                    print(f"{env_id} sac: no {path}, left out", flush=True)
                    continue

                def make(path: Path = path) -> Any:
                    return load_policy(str(path))
            else:
                def make(algo: str = algo, env_id: str = env_id) -> Any:
                    return load_pretrained(algo, env_id)
            for stack in args.stacks:
                for zone in args.zones:
                    t0 = time.perf_counter()
                    episodes = filtered_episodes(
                        env_id, make(), stack, zone, args.episodes, args.seed,
                        demonstrations=demos,
                        task_space={"domain_rows": not args.no_domain_rows})
                    cov = filter_coverage(env_id, episodes, stack, models)
                    # where the transitions outside some bound sit
                    full, position = models
                    tr = episodes_to_transitions(episodes, position.state_indices,
                                                 position.action_indices)
                    p_sdot, p_s = position.transition_errors(tr.states, tr.actions,
                                                             tr.next_states)
                    miss = (np.abs(p_sdot) > position.bounds.e_sdot).any(1) | (
                        np.abs(p_s) > position.bounds.e_s).any(1)
                    if stack == "joint":
                        ft = episodes_to_transitions(episodes, full.state_indices,
                                                     full.action_indices)
                        f_sdot, f_s = full.transition_errors(ft.states, ft.actions,
                                                             ft.next_states)
                        miss |= (np.abs(f_sdot[:, 3:]) > full.bounds.e_sdot[3:]).any(1) | (
                            np.abs(f_s[:, 3:]) > full.bounds.e_s[3:]).any(1)
                    kinds = clip_kinds(probe, episodes)
                    src = source_key(algo, stack, zone)
                    summary.setdefault(model_key(env_id, stack), {"coverage_fresh": {}})[
                        "coverage_fresh"][src] = cov.to_dict()
                    counts = summary["_meta"]["misses"].setdefault(
                        src, {"transitions": 0, "outside": 0, "workspace": 0, "yaw": 0,
                              "clipped_workspace": 0, "clipped_yaw": 0})
                    counts["transitions"] += int(miss.size)
                    counts["outside"] += int(miss.sum())
                    counts["workspace"] += int((miss & (kinds == "workspace")).sum())
                    counts["yaw"] += int((miss & (kinds == "yaw")).sum())
                    counts["clipped_workspace"] += int((kinds == "workspace").sum())
                    counts["clipped_yaw"] += int((kinds == "yaw").sum())
                    print(f"{env_id} {src}: worst {100 * min(cov.sdot_dims + cov.s_dims):.2f} %"
                          f", {int(miss.sum())} of {miss.size} outside, "
                          f"{time.perf_counter() - t0:.0f} s", flush=True)
        probe.close()
        if args.out:
            args.out.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    return summary


def report(summary: dict[str, Any], level: float) -> str:
    """The coverage table (the make-pretrained table's columns) and where the misses sit."""
    meta = summary.get("_meta", {})
    sources: dict[str, str] = {}
    for algo in POLICIES:
        for stack in STACK_LABELS:
            for zone in ("sphere", "cylinder"):
                sources[source_key(algo, stack, zone)] = (
                    f"{LABELS[algo]}, {STACK_LABELS[stack]}, {zone}")
    models = {k: v for k, v in summary.items() if not k.startswith("_")}
    out = [table(models, level, sources=sources)]
    misses = meta.get("misses", {})
    if misses:
        out.append("\n| source | transitions outside a bound (of all, pooled over the tasks) | "
                   "of them at a workspace clip | at the yaw clip | transitions at a workspace"
                   " clip / at the yaw clip |\n|---|--:|--:|--:|--:|")
        for src, label in sources.items():
            c = misses.get(src)
            if c:
                out.append(f"| {label} | {c['outside']} of {c['transitions']} | "
                           f"{c['workspace']} | {c['yaw']} | {c['clipped_workspace']} / "
                           f"{c['clipped_yaw']} |")
        out.append("")
    if meta.get("missing"):
        out.append("Left out: " + "; ".join(f"{k} ({v})" for k, v in meta["missing"].items()))
    return "\n".join(out) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    parser.add_argument("--stacks", nargs="+", default=["joint", "spatial"],
                        choices=("joint", "spatial"))
    parser.add_argument("--zones", nargs="+", default=["sphere", "cylinder"],
                        choices=("sphere", "cylinder"))
    parser.add_argument("--episodes", type=int, default=20,
                        help="episodes per task, policy, stack and zone (20)")
    parser.add_argument("--seed", type=int, default=800_000,
                        help="first reset seed (800000: no calibration source uses it)")
    parser.add_argument("--sac-dir", default="runs",
                        help="folder holding sac-<Task>/policy.pt (default runs)")
    parser.add_argument("--root", default=None,
                        help="Minari store of the joint stack's demonstrations (default: "
                        "Minari's own; collected there when missing)")
    parser.add_argument("--no-domain-rows", action="store_true",
                        help="ablation: the joint stack without the rows that keep the yaw "
                        "off its clip (TaskSpaceWrapper(domain_rows=False))")
    parser.add_argument("--out", type=Path, default=None, help="write the measurements here")
    parser.add_argument("--table", type=Path, default=None,
                        help="print the tables of a file written with --out, collect nothing")
    parser.add_argument("--level", type=float, default=0.995)
    args = parser.parse_args()
    if args.table is not None:
        summary = json.loads(args.table.read_text())
    else:
        if args.episodes < 2:
            parser.error("--episodes must be >= 2 (the episodes are the draws of the tests)")
        summary = collect(args)
    print(report(summary, args.level), end="")


if __name__ == "__main__":
    main()
