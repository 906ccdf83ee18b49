"""``ssp-gym stress``: the fault-injection benchmark of the safety filter as one command.

``--profile`` names one of :data:`ssp_gym.benchmark.stress.PROFILES`; the name is checked when
the command runs (that module is imported then, not when the parser is built: start-up time),
so the profiles are named in one place.
"""

from __future__ import annotations

import argparse

from ssp_gym.cli.args import add_no_progress, add_overwrite, non_negative_int

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``stress`` to the ``ssp-gym`` parser."""
    p = subparsers.add_parser(
        "stress",
        help="fault-injection benchmark of the safety filter (adversaries x faults)",
        description="Run tasks x zone shapes x adversaries x faults (observation noise, action "
        "gain, one- and two-step delay, a zone moved mid-episode, zones closing in on the tool "
        "and breathing, a changed plant, another task's model), each with and without "
        "SafetyFilterWrapper, and the scripted expert bare with no zone under each fault (the "
        "usefulness reference). Writes OUT/stress.csv (one row per cell), stress.json, "
        "stress.md (tables and PASS/FAIL bars, the usefulness ratio per fault) and stress.png; "
        "OUT/episodes.jsonl keeps every finished episode, so rerunning an interrupted command "
        "resumes it.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--profile", default=None, metavar="NAME",
                     help="a shipped stress profile (ssp_gym/benchmark/profiles/stress/NAME.toml,"
                     " ssp_gym.benchmark.stress.PROFILES): quick (a few minutes on 2 cores, the "
                     "default), full (>= 10,000 filtered episodes) and two_arm (the two-arm "
                     "tasks: 1,024 filtered adversary episodes)")
    src.add_argument("--config", default=None,
                     help="path of your own TOML stress profile (its keys: StressConfig's)")
    p.add_argument("--out", default=None, help="output directory (default runs/stress-PROFILE)")
    p.add_argument("--workers", type=non_negative_int, default=0,
                   help="worker processes (default 0: one per core; 1: no subprocesses)")
    p.add_argument("--max-units", type=non_negative_int, default=None,
                   help="compute at most this many work units, then report what ran")
    add_overwrite(p, "write into an --out that holds another profile's run (its report is "
                  "replaced); a run of the same profile is always resumed")
    add_no_progress(p)
    p.set_defaults(func=_stress)


def _stress(args: argparse.Namespace) -> int:
    # (here, not at the top: start-up time, the stress benchmark brings torch and the filter)
    from ssp_gym.benchmark.stress import PROFILES, load_stress_config, run_stress
    from ssp_gym.benchmark.stress.report import bars, cells, verdict
    from ssp_gym.validation import check_choice

    if args.config:
        cfg = load_stress_config(args.config)
    else:
        cfg = PROFILES[check_choice("--profile", args.profile or "quick", tuple(PROFILES))]
    out = args.out or f"runs/stress-{cfg.name}"
    run = run_stress(cfg, out, workers=args.workers, progress=not args.no_progress,
                     max_units=args.max_units, overwrite=args.overwrite)
    results = bars(cells(run.records))
    for b in results:
        print(f"{verdict(b['passed'])}  {b['bar']}: {b['measured']}")
    state = "complete" if run.complete else "PARTIAL"
    print(f"{state}: {run.computed} units computed, {run.reused} reused from {out}; "
          f"{run.wall_seconds:.1f} s")
    for name, path in run.files.items():
        print(f"  {name:4} {path}")
    return 0 if run.complete and all(b["passed"] is not False for b in results) else 1
