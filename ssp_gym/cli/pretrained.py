"""``ssp-gym make-pretrained dynamics`` and ``ssp-gym make-pretrained policies``: the files that
ship inside the package.

Typical use::

    ssp-gym make-pretrained dynamics                  # every task's full-pose and position model
    ssp-gym make-pretrained dynamics --recalibrate    # new error bounds, the weights kept
    ssp-gym make-pretrained policies                  # the shipped DEX / DP / BC policies
    ssp-gym make-pretrained policies --table          # their summary.json as a Markdown table

``dynamics`` runs :func:`ssp_gym.artifacts.dynamics.make_pretrained`; ``policies`` runs
:func:`ssp_gym.artifacts.policies.make_pretrained_policies` (``--reevaluate``,
``--import-run``: :func:`~ssp_gym.artifacts.policies.reevaluate_pretrained`,
:func:`~ssp_gym.artifacts.policies.import_run`). Each subcommand has only its own flags.

The old spellings ``ssp-gym make-pretrained --policies ...`` and ``ssp-gym make-pretrained
--flag ...`` (the dynamics models) still run ``policies`` and ``dynamics`` for one release,
with a deprecation warning (:func:`legacy_argv`). The handlers import the makers (torch, the
envs, the policies) when they run (start-up time of every ``ssp-gym`` command).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ssp_gym.cli.args import (
    DEVICE_HELP,
    add_device,
    add_no_progress,
    add_overwrite,
    add_seed,
    fraction,
    non_negative_float,
    non_negative_int,
    positive_int,
)
from ssp_gym.envs.registration import TASKS  # (import ssp_gym has loaded it)
from ssp_gym.policies.pretrained import PRETRAINED_ALGOS, PRETRAINED_TASKS  # stdlib only

__all__ = ["DYNAMICS_TASKS", "legacy_argv", "register"]

#: The tasks ``make-pretrained dynamics`` makes models for by default (the single-arm tasks).
DYNAMICS_TASKS: tuple[str, ...] = tuple(t.env_id for t in TASKS if t.n_arms == 1)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``make-pretrained`` and its two subcommands to the ``ssp-gym`` parser."""
    group = subparsers.add_parser(
        "make-pretrained",
        help="make the shipped files: dynamics models (dynamics) or DEX / DP / BC policies "
        "(policies)",
        description="Make the files that ship inside the package: `make-pretrained dynamics` "
        "the dynamics models with their error bounds, `make-pretrained policies` the "
        "pretrained policies.",
    )
    which = group.add_subparsers(dest="artifact", metavar="{dynamics,policies}", required=True)
    _register_dynamics(which)
    _register_policies(which)


def _register_dynamics(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "dynamics",
        help="collect data, train and calibrate the shipped full-pose and position-only models",
        description=(
            "For every task: collect scripted-expert demos plus noisy-expert and random-action "
            "episodes (in a temporary directory unless --root), train a full-pose and a "
            "position-only model, calibrate split-conformal error bounds per behaviour "
            "(expert, noisy expert, random, and the --policies-dir policies) on episodes "
            "never trained on, measure their per-dimension coverage on fresh episodes "
            "(expert, noisy expert, random, random against the walls, adversary) and write "
            "<Task>-v0.pt, <Task>-v0-position.pt and summary.json."
        ),
    )
    p.add_argument("--tasks", nargs="+", default=None,
                   help="env ids (default: " + " ".join(DYNAMICS_TASKS) + ")")
    p.add_argument("--episodes", type=positive_int, default=100,
                   help="expert demos to train on (100)")
    p.add_argument("--train-extra", type=non_negative_int, default=25,
                   help="noisy-expert and random episodes (each) added to the training data")
    p.add_argument("--calibration-episodes", type=positive_int, default=1000,
                   help="calibration episodes per behaviour (expert, noisy expert, random; "
                        "1000: the episodes are the independent draws)")
    p.add_argument("--fresh-episodes", type=positive_int, default=100,
                   help="episodes per source (other seeds) for the coverage check (100)")
    p.add_argument("--policy-calibration-episodes", type=positive_int, default=40,
                   help="calibration episodes per --policies-dir policy (40)")
    p.add_argument("--policy-fresh-episodes", type=positive_int, default=20,
                   help="coverage-check episodes per --policies-dir policy (20)")
    p.add_argument("--filtered-calibration-episodes", type=non_negative_int, default=10,
                   help="calibration episodes per --policies-dir policy (DEX, DP, BC) under the "
                        "safety filter, per stack (joint, spatial) and default zone (sphere, "
                        "cylinder): 10, i.e. 40 per policy; 0: no filtered sources")
    p.add_argument("--coverage-level", type=fraction, default=0.995,
                   help="stated per-dimension coverage of the bounds (0.995)")
    p.add_argument("--behaviour-noise", type=non_negative_float, default=0.3,
                   help="noise std of the noisy-expert behaviour (0.3)")
    p.add_argument("--steps", type=positive_int, default=100)
    p.add_argument("--epochs", type=positive_int, default=200)
    p.add_argument("--action-noise", type=non_negative_float, default=0.1,
                   help="expert action noise of the demos, for identifiable g (default 0.1)")
    add_seed(p)
    p.add_argument("--root", default=None, help="keep the datasets here (default: temporary)")
    p.add_argument("--out-dir", default=None,
                   help="output folder (default: the package's ssp_gym/dynamics/pretrained)")
    p.add_argument("--threads", type=positive_int, default=1)
    add_device(p, help=DEVICE_HELP + " (the float64 dynamics models: CUDA or the CPU)")
    p.add_argument("--policies-dir", default=None,
                   help="folder of trained policies (<dir>/dex-<Task>-v0/policy.pt, "
                        "<dir>/dp-<Task>-v0/policy.pt, as `ssp-gym train` writes, or "
                        "<dir>/dex-<Task>.pt as shipped: ssp_gym/policies/pretrained): their "
                        "rollouts are two more calibration sources (with training or "
                        "--recalibrate) and coverage sources (other seeds)")
    p.add_argument("--coverage-confidence", type=fraction, default=0.95,
                   help="probability that each behaviour's coverage is >= the level (the "
                        "training-conditional conformal rank; 0 for the marginal rule)")
    p.add_argument("--per-bound-confidence", action="store_true",
                   help="the confidence holds for each (source, dimension) bound on its own "
                        "(default: for all of a model's bounds at once, Bonferroni, as the "
                        "shipped models; those bounds are a few per cent larger)")
    p.add_argument("--coverage-only", action="store_true",
                   help="re-measure the coverage of the models in --out-dir, no training")
    p.add_argument("--recalibrate", action="store_true",
                   help="keep the weights of the models in --out-dir; recompute their bounds "
                        "and coverage")
    add_no_progress(p)
    add_overwrite(p, "retrain and replace the models --out-dir holds; --coverage-only and "
                  "--recalibrate rewrite them by design")
    p.set_defaults(func=_make_dynamics)


def _register_policies(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "policies",
        help="train, evaluate and record the shipped DEX / DP / BC policies",
        description=(
            "Train DEX, the diffusion policy and BC per task at the paper's budgets with "
            "`ssp-gym train`, store float16 copies as <algo>-<Task>.pt, evaluate each on 20 "
            "held-out episodes (bare; DEX and DP also under the safety filter with each "
            "default zone) and record everything in summary.json. Pairs already made are "
            "skipped (--force remakes them). --root keeps the demonstrations, --seed seeds "
            "the trainings."
        ),
    )
    p.add_argument("--tasks", nargs="+", default=None,
                   help="env ids or bare task names (default " + " ".join(PRETRAINED_TASKS)
                   + ")")
    p.add_argument("--algos", nargs="+", choices=PRETRAINED_ALGOS, default=None,
                   help="algorithms (default " + " ".join(PRETRAINED_ALGOS) + ")")
    p.add_argument("--steps-dex", type=positive_int, default=None,
                   help="DEX env steps (default 100000)")
    p.add_argument("--steps-dp", type=positive_int, default=None,
                   help="diffusion-policy gradient steps (default 20000)")
    p.add_argument("--steps-bc", type=positive_int, default=None,
                   help="BC gradient steps (default 4000)")
    p.add_argument("--demos", type=positive_int, default=None,
                   help="expert demonstrations per task (default 100)")
    p.add_argument("--recovery-demos", type=non_negative_int, default=None,
                   help="the diffusion policy's recovery demonstrations, on every task: expert "
                   "labels at perturbed states under the safety layer (default: per task, "
                   "ssp_gym.policies.demos.DP_RECOVERY_DEMOS, 100 but PegTransfer 0)")
    add_seed(p, help="seed of the trainings")
    p.add_argument("--root", default=None,
                   help="keep the demonstrations here (default: temporary)")
    p.add_argument("--runs-dir", default=None,
                   help="where the training output dirs go (default runs/pretrained)")
    p.add_argument("--out-dir", default=None,
                   help="output folder (default: the package's ssp_gym/policies/pretrained, "
                   "or $SSP_GYM_PRETRAINED_DIR)")
    p.add_argument("--eval-episodes", type=positive_int, default=None,
                   help="held-out evaluation episodes per setting (default 20)")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="torch threads of each training and evaluation (default 1)")
    add_device(p)
    p.add_argument("--tf32", action="store_true", default=None,
                   help="the trainings may compute float32 in TF32 on CUDA (default off)")
    p.add_argument("--force", action="store_true", help="remake pairs that exist already")
    add_overwrite(p, "as --force")
    add_no_progress(p)
    modes = p.add_argument_group("instead of training")
    modes.add_argument("--reevaluate", action="store_true",
                       help="train nothing: evaluate the --out-dir files of --algos x --tasks "
                       "again as they are (bare, and for DEX / DP under the filter, as loaded "
                       "and with for_safety_layer) and update summary.json")
    modes.add_argument("--table", action="store_true",
                       help="make nothing: print the Markdown table of --out-dir's "
                       "summary.json")
    modes.add_argument("--import-run", default=None, metavar="DIR",
                       help="compact, evaluate and record the policy.pt of this `ssp-gym "
                       "train` output dir (needs --algo and --task)")
    modes.add_argument("--algo", choices=PRETRAINED_ALGOS, default=None,
                       help="with --import-run: the run's algorithm")
    modes.add_argument("--task", default=None,
                       help="with --import-run: the run's task (env id or bare name)")
    p.set_defaults(func=_make_policies)


def legacy_argv(argv: list[str]) -> list[str]:
    """``argv`` with the deprecated spellings of ``make-pretrained`` rewritten, with a warning
    on stderr: ``make-pretrained --policies ...`` -> ``make-pretrained policies ...`` and
    ``make-pretrained --flag ...`` (the dynamics models) -> ``make-pretrained dynamics
    --flag ...``; any other ``argv`` unchanged (a bare ``make-pretrained`` asks which).

    Kept for one release: the ``command`` entries of the shipped policies' ``summary.json``
    were recorded in the old spelling.
    """
    if len(argv) < 2 or argv[0] != "make-pretrained" or not argv[1].startswith("-"):
        return argv  # the new spelling, another command, or nothing to make
    if argv[1] in ("-h", "--help"):
        return argv
    which = "policies" if "--policies" in argv else "dynamics"
    old = "--policies" if which == "policies" else "without a subcommand"
    print(f"ssp-gym make-pretrained: warning: make-pretrained {old} is deprecated and goes "
          f"in the next release; use `ssp-gym make-pretrained {which} ...`", file=sys.stderr)
    return ["make-pretrained", which, *(a for a in argv[1:] if a != "--policies")]


def _flags(dests: list[str]) -> str:
    return ", ".join("--" + d.replace("_", "-") for d in dests)


def _make_dynamics(args: argparse.Namespace) -> int:
    # (here, not at the top: start-up time, the maker brings torch, the envs and the policies)
    from ssp_gym.artifacts.dynamics import make_pretrained
    from ssp_gym.dynamics.pretrained_models import PRETRAINED_DIR

    make_pretrained(
        args.tasks or list(DYNAMICS_TASKS),
        Path(args.out_dir) if args.out_dir else PRETRAINED_DIR,
        episodes=args.episodes, steps=args.steps, epochs=args.epochs,
        action_noise=args.action_noise, train_extra=args.train_extra,
        calibration_episodes=args.calibration_episodes, fresh_episodes=args.fresh_episodes,
        policy_calibration_episodes=args.policy_calibration_episodes,
        policy_fresh_episodes=args.policy_fresh_episodes,
        filtered_calibration_episodes=args.filtered_calibration_episodes,
        behaviour_noise=args.behaviour_noise, level=args.coverage_level, seed=args.seed,
        root=args.root, threads=args.threads, policies_dir=args.policies_dir,
        confidence=args.coverage_confidence or None, coverage_only=args.coverage_only,
        simultaneous=not args.per_bound_confidence,
        recalibrate=args.recalibrate, progress=not args.no_progress, device=args.device,
        overwrite=args.overwrite,
    )
    return 0


def _given(args: argparse.Namespace, dests: tuple[str, ...]) -> list[str]:
    """The ``dests`` given on the command line (not ``None`` / ``False``), plus ``seed`` and
    ``device`` when they differ from their defaults."""
    given = [d for d in dests if getattr(args, d) is not None and getattr(args, d) is not False]
    given += ["seed"] if args.seed != 0 else []
    given += ["device"] if args.device != "auto" else []
    return given


def _make_policies(args: argparse.Namespace) -> int:
    # (here, not at the top: start-up time, the maker brings torch, SB3 and the envs)
    import torch

    from ssp_gym.artifacts.policies import (
        EVAL_EPISODES,
        import_run,
        make_pretrained_policies,
        reevaluate_pretrained,
        summary_table,
    )

    episodes = args.eval_episodes or EVAL_EPISODES
    # the evaluations too (--import-run): several of them side by side with torch's default
    # threads each oversubscribe the cores, and the small nets gain nothing from threads
    torch.set_num_threads(args.threads)
    if args.table:
        print(summary_table(args.out_dir))
        return 0
    if args.reevaluate:
        extra = _given(args, ("steps_dex", "steps_dp", "steps_bc", "demos", "recovery_demos",
                              "runs_dir", "force", "import_run", "algo", "task", "root",
                              "tf32"))
        if extra:  # (seed and device too: nothing trains)
            raise ValueError(f"{_flags(extra)} do not apply to --reevaluate (it trains "
                             "nothing)")
        reevaluate_pretrained(args.algos or list(PRETRAINED_ALGOS),
                              args.tasks or list(PRETRAINED_TASKS), args.out_dir,
                              episodes=episodes)
        return 0
    if args.import_run is not None:
        if args.algo is None or args.task is None:
            raise ValueError("--import-run needs --algo and --task (the run's algorithm and "
                             "task)")
        extra = _given(args, ("algos", "tasks", "steps_dex", "steps_dp", "steps_bc", "demos",
                              "recovery_demos", "runs_dir", "force", "root", "tf32"))
        if extra:  # (the training seed is recorded from the run; nothing trains)
            raise ValueError(f"{_flags(extra)} do not apply to --import-run (the run is "
                             "already trained)")
        import_run(args.import_run, args.algo, args.task, out_dir=args.out_dir,
                   episodes=episodes, overwrite=args.overwrite)
        return 0
    if args.algo is not None or args.task is not None:
        raise ValueError("--algo and --task go with --import-run; to train, use --algos and "
                         "--tasks")
    steps = {a: getattr(args, f"steps_{a}") for a in ("dex", "dp", "bc")
             if getattr(args, f"steps_{a}") is not None}
    make_pretrained_policies(
        args.algos or list(PRETRAINED_ALGOS), args.tasks or list(PRETRAINED_TASKS),
        args.out_dir, steps=steps, seed=args.seed, demos=args.demos or 100,
        recovery_demos=None if args.recovery_demos is None else {"dp": args.recovery_demos},
        runs_dir=args.runs_dir or "runs/pretrained", episodes=episodes,
        force=args.force or args.overwrite,
        demo_root=args.root, threads=args.threads, progress=not args.no_progress,
        device=args.device, tf32=bool(args.tf32),
    )
    return 0
