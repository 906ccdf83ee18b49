"""``ssp-gym collect`` and ``ssp-gym train-dynamics`` (datasets and dynamics models).

Datasets are Minari datasets: ``--root DIR`` stores/reads them under ``DIR`` instead of
``$MINARI_DATASETS_PATH`` (or ``~/.minari/datasets`` when unset).

Typical use::

    ssp-gym collect --env SSP/NeedleReach-v0 --episodes 100          # -> ssp/NeedleReach/expert-v0
    ssp-gym train-dynamics --dataset ssp/NeedleReach/expert-v0 --out reach.pt
    ssp-gym train-dynamics --dataset ssp/NeedleReach/expert-v0 --out reach-pos.pt --position-only

The shipped models are made by ``ssp-gym make-pretrained dynamics`` (:mod:`ssp_gym.cli.pretrained`).
The handlers import Minari and torch when they run (start-up time of every ``ssp-gym`` command).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from ssp_gym.cli.args import (
    add_device,
    add_no_progress,
    add_overwrite,
    add_seed,
    fraction,
    int_list,
    nogo_arg,
    non_negative_float,
    positive_float,
    positive_int,
)
from ssp_gym.data.behaviours import BEHAVIOURS  # numpy only: cheap at start-up
from ssp_gym.outputs import check_output_file

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``collect`` and ``train-dynamics`` to the ``ssp-gym`` parser."""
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
    add_seed(p, help="episode i is reset with seed+i")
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
    add_overwrite(p, "replace an existing dataset")
    add_no_progress(p)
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
    add_overwrite(p, "replace an existing --out checkpoint (kept as it was if training fails)")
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
    add_seed(p)
    p.add_argument("--val-fraction", type=fraction, default=0.1)
    p.add_argument("--loss-weighting", choices=("normalized", "paper"), default="normalized",
                   help="per-dimension error scaling (default normalized; paper = raw L1)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    add_device(p, help="where the model trains: auto (default: CUDA if available, else the "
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
    add_no_progress(p)
    p.set_defaults(func=_cmd_train)


def _cmd_collect(args: argparse.Namespace) -> int:
    from ssp_gym.data import collect_demonstrations  # (start-up time: Minari, the envs)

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
    """The env a Minari dataset was recorded in, made from its stored spec and kwargs (the SSP
    ids are registered: ``import ssp_gym`` ran before this module)."""
    return ds.recover_environment()


def _cmd_train(args: argparse.Namespace) -> int:
    # (here, not at the top: start-up time, Minari and torch)
    from ssp_gym.data import dataset_root, load_episodes
    from ssp_gym.data.minari_io import open_dataset
    from ssp_gym.dynamics import ControlAffineODE, TrainConfig, coverage, train_dynamics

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
