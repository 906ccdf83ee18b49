"""``ssp-gym collect``, ``ssp-gym train-dynamics`` and ``ssp-gym make-pretrained``.

Datasets are Minari datasets: ``--root DIR`` stores/reads them under ``DIR`` instead of
``$MINARI_DATASETS_PATH`` (or ``~/.minari/datasets`` when unset).

Typical use::

    ssp-gym collect --env SSP/NeedleReach-v0 --episodes 100          # -> ssp/NeedleReach/expert-v0
    ssp-gym train-dynamics --dataset ssp/NeedleReach/expert-v0 --out reach.pt
    ssp-gym train-dynamics --dataset ssp/NeedleReach/expert-v0 --out reach-pos.pt --position-only
    ssp-gym make-pretrained                                          # every task, both models
    ssp-gym make-pretrained --policies                 # the shipped DEX / DP / BC policies

``make-pretrained --policies`` is :func:`ssp_gym.policies.make_pretrained.make_pretrained_policies`
(and ``--import-run`` its :func:`~ssp_gym.policies.make_pretrained.import_run`); it is
registered here because one subcommand makes both kinds of shipped files.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from ssp_gym.cli_args import (
    DEVICE_HELP,
    device_arg,
    fraction,
    int_list,
    nogo_arg,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
)
from ssp_gym.data.behaviours import BEHAVIOURS

ALL_TASKS: tuple[str, ...] = (
    "SSP/NeedleReach-v0",
    "SSP/NeedlePick-v0",
    "SSP/GauzeRetrieve-v0",
    "SSP/PegTransfer-v0",
    "SSP/PathFollow-v0",
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the dynamics subcommands to the ``ssp-gym`` parser."""
    p = subparsers.add_parser(
        "collect",
        help="roll out the scripted expert (or a behaviour policy) and write a Minari dataset",
        description=("Roll out env.unwrapped.oracle_action (or --behaviour) and write a "
                     "Minari dataset."),
    )
    p.add_argument("--env", required=True, help="environment id, e.g. SSP/NeedleReach-v0")
    p.add_argument("--episodes", type=positive_int, default=100,
                   help="episodes to record (default 100)")
    p.add_argument("--steps", type=positive_int, default=100,
                   help="steps per episode (default 100)")
    p.add_argument("--nogo", type=nogo_arg, default=None,
                   help="no-go zone: sphere, cylinder, none, or a JSON dict/list")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed+i")
    p.add_argument("--dataset-id", default=None,
                   help="Minari id (default ssp/<Task>[-<zone>]/expert-v0)")
    p.add_argument("--root", default=None, help="dataset directory (default: Minari's)")
    p.add_argument("--action-noise", type=non_negative_float, default=0.0,
                   help="std of Gaussian noise on the expert action (default 0)")
    p.add_argument("--behaviour", choices=BEHAVIOURS, default=None,
                   help="collect with a seeded behaviour policy (ssp_gym.data.behaviours): "
                        "expert, noisy-expert, random, or mixed (episodes cycle through the "
                        "three); default: the plain expert")
    p.add_argument("--behaviour-noise", type=non_negative_float, default=0.3,
                   help="noise std of the noisy-expert behaviour (default 0.3)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_collect)

    p = subparsers.add_parser(
        "train-dynamics",
        help="train the control-affine Neural ODE on a Minari dataset",
        description=(
            "Train sdot = f(s) + g(s) a (paper defaults: 200 epochs, 10-step rollouts, batches "
            "of 20 segments, L1, RMSprop 1e-3). An epoch visits every training transition once "
            "as disjoint segments. Whole episodes are held out for the validation loss and the "
            "error bounds E_sdot, E_s stored in the checkpoint."
        ),
    )
    p.add_argument("--dataset", required=True, help="Minari dataset id")
    p.add_argument("--root", default=None, help="dataset directory (default: Minari's)")
    p.add_argument("--out", required=True, help="checkpoint path (.pt)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out checkpoint (kept as it was if training fails)")
    p.add_argument("--position-only", action="store_true",
                   help="model xdot = f(x) + g(x) u on obs[0:3], action[0:3]")
    p.add_argument("--state-indices", type=int_list, default=None,
                   help="observation entries forming the state (default 0,1,2,3,4,5)")
    p.add_argument("--action-indices", type=int_list, default=None,
                   help="action entries modelled (default 0,1,2,3)")
    p.add_argument("--angle-dims", type=int_list, default=None,
                   help="state positions that are angles (default: those from obs[3:6])")
    p.add_argument("--hidden", type=int_list, default=[64], help="hidden widths (default 64)")
    p.add_argument("--control-dt", type=positive_float, default=0.1,
                   help="seconds per step (0.1)")
    p.add_argument("--substeps", type=positive_int, default=1,
                   help="RK4 steps per control step (1)")
    p.add_argument("--epochs", type=positive_int, default=200)
    p.add_argument("--horizon", type=positive_int, default=10)
    p.add_argument("--batch", type=positive_int, default=20)
    p.add_argument("--lr", type=positive_float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=fraction, default=0.1)
    p.add_argument("--loss-weighting", choices=("normalized", "paper"), default="normalized",
                   help="per-dimension error scaling (default normalized; paper = raw L1)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--device", type=device_arg, default="auto",
                   help="where the model trains: auto (default: CUDA if available, else the "
                   "CPU; the model is float64, which MPS lacks), cpu, cuda or cuda:N; the "
                   "checkpoint loads anywhere and the safety filter evaluates it on the CPU")
    p.add_argument("--calibration-dataset", nargs="+", default=None,
                   help="dataset(s) of other episodes (e.g. `collect --behaviour mixed`) to "
                        "calibrate the error bounds on (default: the held-out episodes)")
    p.add_argument("--coverage-level", type=fraction, default=0.995,
                   help="stated per-dimension coverage of the conformal bounds (0.995)")
    p.add_argument("--bound-method", choices=("conformal", "max"), default="conformal",
                   help="split conformal at --coverage-level (default) or the plain maxima")
    p.add_argument("--coverage-dataset", default=None,
                   help="a second dataset of fresh episodes to report bound coverage on")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = subparsers.add_parser(
        "make-pretrained",
        help="collect data, train and calibrate the shipped full-pose and position-only models "
        "(--policies: train, evaluate and record the shipped DEX / DP / BC policies)",
        description=(
            "For every task: collect scripted-expert demos plus noisy-expert and random-action "
            "episodes (in a temporary directory unless --root), train a full-pose and a "
            "position-only model, calibrate split-conformal error bounds per behaviour "
            "(expert, noisy expert, random, and the --policies-dir policies) on episodes "
            "never trained on, measure their "
            "per-dimension coverage on fresh episodes (expert, noisy expert, random, random "
            "against the walls, adversary) and write <Task>-v0.pt, <Task>-v0-position.pt and "
            "summary.json. With --policies: the shipped pretrained policies instead (see that "
            "group below)."
        ),
    )
    p.add_argument("--tasks", nargs="+", default=None,
                   help="env ids (default: every task); with --policies also bare task names "
                   "(default NeedleReach NeedlePick GauzeRetrieve PegTransfer)")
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
    p.add_argument("--coverage-level", type=fraction, default=0.995,
                   help="stated per-dimension coverage of the bounds (0.995)")
    p.add_argument("--behaviour-noise", type=non_negative_float, default=0.3,
                   help="noise std of the noisy-expert behaviour (0.3)")
    p.add_argument("--steps", type=positive_int, default=100)
    p.add_argument("--epochs", type=positive_int, default=200)
    p.add_argument("--action-noise", type=non_negative_float, default=0.1,
                   help="expert action noise of the demos, for identifiable g (default 0.1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--root", default=None, help="keep the datasets here (default: temporary)")
    p.add_argument("--out-dir", default=None,
                   help="output folder (default: the package's ssp_gym/dynamics/pretrained; "
                   "with --policies ssp_gym/policies/pretrained, or $SSP_GYM_PRETRAINED_DIR)")
    p.add_argument("--threads", type=positive_int, default=1)
    p.add_argument("--device", type=device_arg, default="auto",
                   help=DEVICE_HELP + " (the float64 dynamics models: CUDA or the CPU)")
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
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--overwrite", action="store_true",
                   help="retrain and replace the models --out-dir holds (with --policies: "
                   "as --force); --coverage-only and --recalibrate rewrite them by design")
    _add_policy_args(p)
    _DYNAMICS_ONLY.update({dest: p.get_default(dest) for dest in _DYNAMICS_ONLY})
    p.set_defaults(func=_cmd_make_pretrained)


#: ``make-pretrained`` options of the dynamics models only -> their defaults (filled by
#: :func:`register`); giving one with ``--policies`` is an error.
_DYNAMICS_ONLY: dict[str, Any] = dict.fromkeys(
    ("episodes", "train_extra", "calibration_episodes", "fresh_episodes",
     "policy_calibration_episodes", "policy_fresh_episodes", "coverage_level",
     "behaviour_noise", "steps", "epochs", "action_noise", "policies_dir",
     "coverage_confidence", "per_bound_confidence", "coverage_only", "recalibrate"))
#: ``make-pretrained`` options of ``--policies`` only (default ``None`` / ``False``).
_POLICY_ONLY: tuple[str, ...] = ("algos", "steps_dex", "steps_dp", "steps_bc", "demos",
                                 "recovery_demos", "runs_dir", "eval_episodes", "force",
                                 "import_run", "algo", "task", "table", "tf32", "reevaluate")


def _add_policy_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "pretrained policies (--policies)",
        "Train DEX, the diffusion policy and BC per task at the paper's budgets with `ssp-gym "
        "train`, store float16 copies as <algo>-<Task>.pt, evaluate each on 20 held-out "
        "episodes (bare; DEX and DP also under the safety filter with each default zone) and "
        "record everything in summary.json. Pairs already made are skipped (--force remakes "
        "them). --root keeps the demonstrations, --seed seeds the trainings.")
    g.add_argument("--policies", action="store_true",
                   help="make the shipped policies instead of the dynamics models")
    g.add_argument("--algos", nargs="+", choices=("dex", "dp", "bc"), default=None,
                   help="algorithms (default dex dp bc)")
    g.add_argument("--steps-dex", type=positive_int, default=None,
                   help="DEX env steps (default 100000)")
    g.add_argument("--steps-dp", type=positive_int, default=None,
                   help="diffusion-policy gradient steps (default 20000)")
    g.add_argument("--steps-bc", type=positive_int, default=None,
                   help="BC gradient steps (default 4000)")
    g.add_argument("--demos", type=positive_int, default=None,
                   help="expert demonstrations per task (default 100)")
    g.add_argument("--recovery-demos", type=non_negative_int, default=None,
                   help="the diffusion policy's recovery demonstrations, on every task: expert "
                   "labels at perturbed states under the safety layer (default: per task, "
                   "ssp_gym.policies.demos.DP_RECOVERY_DEMOS, 100 but PegTransfer 0)")
    g.add_argument("--runs-dir", default=None,
                   help="where the training output dirs go (default runs/pretrained)")
    g.add_argument("--eval-episodes", type=positive_int, default=None,
                   help="held-out evaluation episodes per setting (default 20)")
    g.add_argument("--force", action="store_true", help="remake pairs that exist already")
    g.add_argument("--tf32", action="store_true", default=None,
                   help="the trainings may compute float32 in TF32 on CUDA (default off)")
    g.add_argument("--reevaluate", action="store_true",
                   help="train nothing: evaluate the --out-dir files of --algos x --tasks "
                   "again as they are (bare, and for DEX / DP under the filter, as loaded and "
                   "with for_safety_layer) and update summary.json")
    g.add_argument("--table", action="store_true",
                   help="make nothing: print the Markdown table of --out-dir's summary.json")
    g.add_argument("--import-run", default=None, metavar="DIR",
                   help="instead of training: compact, evaluate and record the policy.pt of "
                   "this `ssp-gym train` output dir (needs --algo and --task)")
    g.add_argument("--algo", choices=("dex", "dp", "bc"), default=None,
                   help="with --import-run: the run's algorithm")
    g.add_argument("--task", default=None,
                   help="with --import-run: the run's task (env id or bare name)")


def _cmd_collect(args: argparse.Namespace) -> int:
    from ssp_gym.data import collect_demonstrations

    t0 = time.perf_counter()
    ds = collect_demonstrations(
        args.env,
        args.episodes,
        max_steps=args.steps,
        seed=args.seed,
        dataset_id=args.dataset_id,
        nogo=args.nogo,
        root=args.root,
        overwrite=args.overwrite,
        action_noise=args.action_noise,
        behaviour=args.behaviour,
        behaviour_noise=args.behaviour_noise,
        progress=not args.no_progress,
    )
    print(f"wrote Minari dataset {ds.id!r}: {ds.total_episodes} episodes, {ds.total_steps} "
          f"steps in {time.perf_counter() - t0:.1f} s")
    return 0


def _format_vec(v: Any) -> str:
    return "[" + ", ".join(f"{float(x):.3g}" for x in v) + "]"


def _print_bounds(model: Any) -> None:
    b = model.bounds
    if b is None:
        print("no held-out episodes: no error bounds (use --val-fraction > 0)")
        return
    print(f"E_sdot (L1) {b.E_sdot:.4g}   per dim {_format_vec(b.e_sdot)}")
    how = (f"split conformal at level {b.level} on {b.n_cal}" if b.method == "conformal"
           else f"maxima over {b.num_transitions}")
    print(f"E_s    (L1) {b.E_s:.4g}   per dim {_format_vec(b.e_s)}   ({how} transitions)")


def _dataset_env(ds: Any) -> Any:
    """The env a Minari dataset was recorded in, made from its stored spec and kwargs."""
    import ssp_gym  # noqa: F401  (registers the SSP ids)

    return ds.recover_environment()


def _cmd_train(args: argparse.Namespace) -> int:
    from ssp_gym.data import dataset_root, load_episodes
    from ssp_gym.data.minari_io import open_dataset
    from ssp_gym.dynamics import ControlAffineODE, TrainConfig, coverage, train_dynamics
    from ssp_gym.outputs import check_output_file

    # the checkpoint's place is checked before any data is read or anything trained
    out = check_output_file(args.out, overwrite=args.overwrite, flag="--out")
    with dataset_root(args.root):
        ds = open_dataset(args.dataset)  # a missing or broken dataset: a ValueError saying so
        env_id = ds.env_spec.id if ds.env_spec is not None else None
        episodes = load_episodes(ds)
        env = _dataset_env(ds) if ds.env_spec is not None else None
    calibration = None
    if args.calibration_dataset:
        calibration = [ep for name in args.calibration_dataset
                       for ep in load_episodes(name, root=args.root)]
    kwargs: dict[str, Any] = {
        "hidden": args.hidden,
        "control_dt": args.control_dt,
        "substeps": args.substeps,
        "env_id": env_id,
    }
    if args.state_indices is not None:
        kwargs["state_indices"] = args.state_indices
    if args.action_indices is not None:
        kwargs["action_indices"] = args.action_indices
    if args.angle_dims is not None:
        kwargs["angle_dims"] = args.angle_dims
    model = (ControlAffineODE.position_only(**kwargs) if args.position_only
             else ControlAffineODE(**kwargs))
    cfg = TrainConfig(
        epochs=args.epochs, horizon=args.horizon, batch_size=args.batch, lr=args.lr,
        val_fraction=args.val_fraction, seed=args.seed, loss_weighting=args.loss_weighting,
        num_threads=args.threads, bound_method=args.bound_method,
        coverage_level=args.coverage_level,
    )
    try:
        result = train_dynamics(episodes, model, cfg, progress=not args.no_progress,
                                calibration=calibration, env=env, device=args.device)
    finally:
        if env is not None:
            env.close()
    h = result.history
    print(f"trained {args.epochs} epochs ({h.optimizer_steps} optimiser steps) in "
          f"{h.seconds:.1f} s: train loss {h.train_loss[-1]:.4g}, val loss "
          f"{h.val_loss[-1]:.4g} (best epoch {h.best_epoch})")
    _print_bounds(result.model)
    if args.coverage_dataset is not None:
        fresh = load_episodes(args.coverage_dataset, root=args.root)
        cov = coverage(result.model, fresh)
        result.model.info["coverage_fresh"] = cov.to_dict()
        print(f"coverage on {cov.num_transitions} fresh transitions: per-dim sdot "
              f"{_format_vec(cov.sdot_dims)}, s {_format_vec(cov.s_dims)}; L1 sdot "
              f"{cov.sdot_l1:.3f}, s {cov.s_l1:.3f}")
    result.model.save(out)  # written beside it and renamed into place
    print(f"saved {out}")
    return 0


def _cmd_make_pretrained(args: argparse.Namespace) -> int:
    from ssp_gym.dynamics.make_pretrained import make_pretrained
    from ssp_gym.dynamics.pretrained_models import PRETRAINED_DIR

    if args.policies:
        return _cmd_make_pretrained_policies(args)
    given = [dest for dest in _POLICY_ONLY
             if getattr(args, dest) is not None and getattr(args, dest) is not False]
    if given:
        raise ValueError(f"{_flags(given)} only apply with --policies")
    make_pretrained(
        args.tasks or list(ALL_TASKS), Path(args.out_dir) if args.out_dir else PRETRAINED_DIR,
        episodes=args.episodes, steps=args.steps, epochs=args.epochs,
        action_noise=args.action_noise, train_extra=args.train_extra,
        calibration_episodes=args.calibration_episodes, fresh_episodes=args.fresh_episodes,
        policy_calibration_episodes=args.policy_calibration_episodes,
        policy_fresh_episodes=args.policy_fresh_episodes,
        behaviour_noise=args.behaviour_noise, level=args.coverage_level, seed=args.seed,
        root=args.root, threads=args.threads, policies_dir=args.policies_dir,
        confidence=args.coverage_confidence or None, coverage_only=args.coverage_only,
        simultaneous=not args.per_bound_confidence,
        recalibrate=args.recalibrate, progress=not args.no_progress, device=args.device,
        overwrite=args.overwrite,
    )
    return 0


def _flags(dests: list[str]) -> str:
    return ", ".join("--" + d.replace("_", "-") for d in dests)


def _cmd_make_pretrained_policies(args: argparse.Namespace) -> int:
    from ssp_gym.policies.make_pretrained import (
        EVAL_EPISODES,
        import_run,
        make_pretrained_policies,
    )
    from ssp_gym.policies.pretrained import PRETRAINED_ALGOS, PRETRAINED_TASKS

    given = [d for d, default in _DYNAMICS_ONLY.items() if getattr(args, d) != default]
    if given:
        raise ValueError(f"{_flags(given)} only apply to the dynamics models, not --policies")
    episodes = args.eval_episodes or EVAL_EPISODES
    import torch

    # the evaluations too (--import-run): several of them side by side with torch's default
    # threads each oversubscribe the cores, and the small nets gain nothing from threads
    torch.set_num_threads(args.threads)
    if args.table:
        from ssp_gym.policies.make_pretrained import summary_table

        print(summary_table(args.out_dir))
        return 0
    if args.reevaluate:
        extra = [d for d in ("steps_dex", "steps_dp", "steps_bc", "demos", "recovery_demos",
                             "runs_dir", "force", "import_run", "algo", "task", "root",
                             "tf32")
                 if getattr(args, d) is not None and getattr(args, d) is not False]
        extra += ["seed"] if args.seed != 0 else []
        extra += ["device"] if args.device != "auto" else []  # nothing trains
        if extra:
            raise ValueError(f"{_flags(extra)} do not apply to --reevaluate (it trains "
                             "nothing)")
        from ssp_gym.policies.make_pretrained import reevaluate_pretrained

        reevaluate_pretrained(args.algos or list(PRETRAINED_ALGOS),
                              args.tasks or list(PRETRAINED_TASKS), args.out_dir,
                              episodes=episodes)
        return 0
    if args.import_run is not None:
        if args.algo is None or args.task is None:
            raise ValueError("--import-run needs --algo and --task (the run's algorithm and "
                             "task)")
        extra = [d for d in ("algos", "tasks", "steps_dex", "steps_dp", "steps_bc", "demos",
                             "recovery_demos", "runs_dir", "force", "root", "tf32")
                 if getattr(args, d) is not None and getattr(args, d) is not False]
        extra += ["seed"] if args.seed != 0 else []  # the training seed: recorded from the run
        extra += ["device"] if args.device != "auto" else []  # nothing trains
        if extra:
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
