"""``ssp-gym benchmark``: the paper's experiments as one command.

The handler imports the benchmark (torch, the policies, the safety layer) when it runs
(start-up time of every ``ssp-gym`` command).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from ssp_gym.cli.args import (
    add_device,
    add_no_progress,
    add_overwrite,
    gpu_share,
    name_spec,
    non_negative_int,
)

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``benchmark`` to the ``ssp-gym`` parser."""
    p = subparsers.add_parser(
        "benchmark",
        help="run the paper's benchmark grid (collect, train, evaluate, tables, plots)",
        description="Run a benchmark profile: tasks x zone shapes x policies x (bare / SSP "
        "safety layer) x seeds x rollouts, the path-following experiment and the gain "
        "ablations. Writes OUT/rollouts.csv (every rollout), OUT/summary.csv|json, "
        "OUT/results.md (paper-style tables) and PNG figures. Finished units are cached in OUT, "
        "so rerunning an interrupted command resumes it.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--profile", default=None,
                     help="a shipped profile (ssp_gym/benchmark/profiles/NAME.toml): quick, "
                     "full, results, table2, random_zones, ...; default quick")
    src.add_argument("--config", default=None, help="path of your own TOML profile")
    p.add_argument("--out", default=None, help="output directory (default runs/benchmark-NAME)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local process pool (default) or Ray")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (auto, ray://host:10001); default a local instance")
    p.add_argument("--workers", type=non_negative_int, default=None,
                   help="local processes (default the profile's; 0: one per core)")
    add_device(p, default=None,
               help="where the trainings run (default the profile's `device`, auto: CUDA, "
               "else MPS, else the CPU of the machine a unit runs on); cpu, cuda, cuda:N, "
               "mps. The evaluation cells always run on the CPU")
    p.add_argument("--gpus-per-unit", type=gpu_share, default=None, metavar="N",
                   help="--backend ray: GPUs each training unit requests, e.g. 0.25 (four "
                   "trainings per GPU) or 1 (default the profile's; unset: 1 for a CUDA "
                   "device or auto on a cluster with GPUs, else 0); evaluation units request "
                   "none")
    p.add_argument("--tf32", action="store_true", default=None,
                   help="the trainings may compute float32 in TF32 on CUDA (faster, less "
                   "precise; part of their cache keys)")
    add_no_progress(p, "no progress bars")
    p.add_argument("--train", action="store_true",
                   help="train every policy at the profile's budgets, also those it takes from "
                   "the shipped pretrained files (the quick profile's DP and DEX)")
    p.add_argument("--reuse", action="append", default=[], metavar="DIR",
                   help="another run's directory: trained policies it finished with the same "
                   "settings are copied into OUT instead of trained again (repeatable; e.g. "
                   "the random_zones profile with --reuse benchmarks/full_run)")
    p.add_argument("--no-train", action="store_true",
                   help="train nothing: evaluate only the cells whose policies are trained "
                   "(e.g. at the end of a sitting, before committing the cells)")
    add_overwrite(p, "write into an --out that holds another profile's run or other files "
                  "(their report files are replaced); a run of the same profile always resumes")
    p.add_argument("--policy", action="append", default=[], type=name_spec,
                   metavar="NAME=SPEC",
                   help="add your own agent to the profile's [custom_policies] and policies "
                   "(repeatable): SPEC is an SB3 model zip, an ssp-gym .pt policy file or a "
                   "factory 'package.module:function' called with the env id; rows NAME and "
                   "SSP-NAME")
    p.add_argument("--status", action="store_true",
                   help="run nothing: print what OUT holds of the profile (trainings done or "
                   "at which step, cells done and to do)")
    p.set_defaults(func=_benchmark)


def _benchmark(args: argparse.Namespace) -> int:
    # (here, not at the top: start-up time, the benchmark brings torch and the policies)
    from ssp_gym.benchmark import load_config, run_benchmark
    from ssp_gym.benchmark.grid.report import main_table, rollout_rows, summarise

    cfg = load_config(args.config or args.profile or "quick")
    if args.train:
        cfg.pretrained = []
    overrides = {key: getattr(args, key) for key in ("device", "gpus_per_unit", "tf32")
                 if getattr(args, key) is not None}
    if overrides:  # checked as the profile's own keys are
        cfg = dataclasses.replace(cfg, **overrides)
    if args.policy:
        given = dict(args.policy)
        if len(given) != len(args.policy):
            raise ValueError("--policy names a policy twice")
        from ssp_gym.benchmark.grid.agents import with_custom_policies  # (start-up time)

        cfg = with_custom_policies(cfg, given)
    out = args.out or f"runs/benchmark-{cfg.name}"
    if args.status:
        return _status(cfg, out, args.reuse)
    run = run_benchmark(cfg, out, backend=args.backend, workers=args.workers,
                        address=args.address, progress=not args.no_progress, reuse=args.reuse,
                        train=not args.no_train, overwrite=args.overwrite)
    print(main_table(summarise(rollout_rows(run.cells))))
    done = ", ".join(f"{k} {v}" for k, v in run.computed.items() if v)
    reused = ", ".join(f"{k} {v}" for k, v in run.cached.items() if v and k != "adopted")
    adopted = (f"; trained policies copied from {', '.join(args.reuse)}: "
               f"{run.cached['adopted']}" if args.reuse else "")
    print(f"computed: {done or 'nothing'}; reused from {out}: {reused or 'nothing'}{adopted}; "
          f"{run.wall_seconds:.1f} s")
    for name, path in run.files.items():
        print(f"  {name:13} {path}")
    return 0


def _print_places(places: dict[str, int]) -> None:
    """One line per place units ran (ssp_gym.benchmark.grid.placement)."""
    for label, n in places.items():
        print(f"  ran on {label}: {n}")


def _status(cfg: Any, out: str, reuse: list[str]) -> int:
    from ssp_gym.benchmark import benchmark_status  # (start-up time)

    st = benchmark_status(cfg, out, reuse)
    print(f"{cfg.name} in {out}")
    done = sum(r["state"] == "done" for r in st["train"])
    copied = sum(r["state"].startswith("done in ") for r in st["train"])
    print(f"trainings: {done} of {len(st['train'])} done"
          + (f", {copied} to be copied from --reuse" if copied else ""))
    _print_places(st["places"]["train"])
    for r in st["train"]:
        if r["state"] != "done":
            print(f"  {r['unit']:24} {r['state']:20} step {r['step']} of {r['steps']}")
    c = st["cells"]
    print(f"cells: {c['done']} done, {c['todo']} to evaluate, {c['waiting']} waiting for a "
          "policy")
    _print_places(st["places"]["cells"])
    if st["paths"] is not None:
        print(f"path experiment: {'done' if st['paths'] else 'to do'}")
    return 0
