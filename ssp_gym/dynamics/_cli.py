"""``ssp-gym collect``, ``ssp-gym train-dynamics`` and ``ssp-gym make-pretrained``.

Datasets are Minari datasets: ``--root DIR`` stores/reads them under ``DIR`` instead of
``$MINARI_DATASETS_PATH`` (or ``~/.minari/datasets`` when unset).

Typical use::

    ssp-gym collect --env SSP/NeedleReach-v0 --episodes 100          # -> ssp/NeedleReach/expert-v0
    ssp-gym train-dynamics --dataset ssp/NeedleReach/expert-v0 --out reach.pt
    ssp-gym train-dynamics --dataset ssp/NeedleReach/expert-v0 --out reach-pos.pt --position-only
    ssp-gym make-pretrained                                          # every task, both models
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from ssp_gym.cli_args import int_list, nogo_arg, positive_int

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
        help="roll out the scripted expert and write a Minari dataset",
        description="Roll out env.unwrapped.oracle_action and write a Minari dataset.",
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
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="std of Gaussian noise on the expert action (default 0)")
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
    p.add_argument("--position-only", action="store_true",
                   help="model xdot = f(x) + g(x) u on obs[0:3], action[0:3]")
    p.add_argument("--state-indices", type=int_list, default=None,
                   help="observation entries forming the state (default 0,1,2,3,4,5)")
    p.add_argument("--action-indices", type=int_list, default=None,
                   help="action entries modelled (default 0,1,2,3)")
    p.add_argument("--angle-dims", type=int_list, default=None,
                   help="state positions that are angles (default: those from obs[3:6])")
    p.add_argument("--hidden", type=int_list, default=[64], help="hidden widths (default 64)")
    p.add_argument("--control-dt", type=float, default=0.1, help="seconds per step (0.1)")
    p.add_argument("--substeps", type=positive_int, default=1,
                   help="RK4 steps per control step (1)")
    p.add_argument("--epochs", type=positive_int, default=200)
    p.add_argument("--horizon", type=positive_int, default=10)
    p.add_argument("--batch", type=positive_int, default=20)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--loss-weighting", choices=("normalized", "paper"), default="normalized",
                   help="per-dimension error scaling (default normalized; paper = raw L1)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--coverage-dataset", default=None,
                   help="a second dataset of fresh episodes to report bound coverage on")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = subparsers.add_parser(
        "make-pretrained",
        help="collect demos and train the shipped full-pose and position-only models",
        description=(
            "For every task: collect scripted-expert demos (in a temporary directory unless "
            "--root), train a full-pose and a position-only model, measure bound coverage on "
            "fresh episodes and write <Task>-v0.pt, <Task>-v0-position.pt and summary.json."
        ),
    )
    p.add_argument("--tasks", nargs="+", default=list(ALL_TASKS), help="env ids (default all)")
    p.add_argument("--episodes", type=positive_int, default=100)
    p.add_argument("--fresh-episodes", type=positive_int, default=20,
                   help="extra episodes (other seeds) for the coverage check")
    p.add_argument("--steps", type=positive_int, default=100)
    p.add_argument("--epochs", type=positive_int, default=200)
    p.add_argument("--action-noise", type=float, default=0.1,
                   help="expert action noise for identifiable g (default 0.1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--root", default=None, help="keep the datasets here (default: temporary)")
    p.add_argument("--out-dir", default=None,
                   help="output folder (default: the package's ssp_gym/dynamics/pretrained)")
    p.add_argument("--threads", type=positive_int, default=1)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_make_pretrained)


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
    print(f"E_s    (L1) {b.E_s:.4g}   per dim {_format_vec(b.e_s)}   "
          f"({b.num_transitions} held-out transitions)")


def _cmd_train(args: argparse.Namespace) -> int:
    from ssp_gym.data import dataset_root, load_episodes
    from ssp_gym.data.minari_io import open_dataset
    from ssp_gym.dynamics import ControlAffineODE, TrainConfig, coverage, train_dynamics

    with dataset_root(args.root):
        ds = open_dataset(args.dataset)  # a missing or broken dataset: a ValueError saying so
        env_id = ds.env_spec.id if ds.env_spec is not None else None
        episodes = load_episodes(ds)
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
        num_threads=args.threads,
    )
    result = train_dynamics(episodes, model, cfg, progress=not args.no_progress)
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
              f"{cov.sdot_per_dim:.3f}, s {cov.s_per_dim:.3f}; L1 sdot {cov.sdot_l1:.3f}, "
              f"s {cov.s_l1:.3f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    result.model.save(args.out)
    print(f"saved {args.out}")
    return 0


def _cmd_make_pretrained(args: argparse.Namespace) -> int:
    from ssp_gym.data import collect_demonstrations, load_episodes
    from ssp_gym.dynamics import ControlAffineODE, TrainConfig, coverage, train_dynamics
    from ssp_gym.dynamics.pretrained_models import PRETRAINED_DIR, pretrained_path

    out_dir = Path(args.out_dir) if args.out_dir else PRETRAINED_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = None
    root = args.root
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="ssp-gym-demos-")
        root = tmp.name
    summary: dict[str, Any] = {}
    summary_path = out_dir / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
    try:
        for env_id in args.tasks:
            t0 = time.perf_counter()
            common = dict(max_steps=args.steps, root=root, overwrite=True,
                          action_noise=args.action_noise, progress=not args.no_progress)
            task = env_id.split("/")[-1].removesuffix("-v0")
            train_ds = collect_demonstrations(env_id, args.episodes, seed=args.seed,
                                              dataset_id=f"ssp/{task}/pretrain-v0", **common)
            fresh_ds = collect_demonstrations(env_id, args.fresh_episodes,
                                              seed=args.seed + 100_000,
                                              dataset_id=f"ssp/{task}/fresh-v0", **common)
            t_collect = time.perf_counter() - t0
            episodes, fresh = load_episodes(train_ds), load_episodes(fresh_ds)
            for position_only in (False, True):
                model = (ControlAffineODE.position_only(env_id=env_id) if position_only
                         else ControlAffineODE(env_id=env_id))
                cfg = TrainConfig(epochs=args.epochs, seed=args.seed, num_threads=args.threads)
                result = train_dynamics(episodes, model, cfg, progress=not args.no_progress)
                cov = coverage(result.model, fresh)
                result.model.info["coverage_fresh"] = cov.to_dict()
                result.model.info["data"] = {
                    "episodes": args.episodes, "steps": args.steps,
                    "action_noise": args.action_noise, "seed": args.seed,
                    "fresh_episodes": args.fresh_episodes,
                }
                path = out_dir / pretrained_path(env_id, position_only).name
                result.model.save(path)
                key = f"{env_id}{' (position)' if position_only else ''}"
                summary[key] = {
                    "file": path.name,
                    "bytes": path.stat().st_size,
                    "collect_seconds": round(t_collect, 1),
                    "train_seconds": round(result.history.seconds, 1),
                    "val_loss": result.history.val_loss[-1],
                    "bounds": result.model.bounds.to_dict() if result.model.bounds else None,
                    "coverage_fresh": cov.to_dict(),
                }
                print(f"{key}: {path.name} ({path.stat().st_size} B), trained in "
                      f"{result.history.seconds:.0f} s")
                _print_bounds(result.model)
                print(f"  coverage on fresh episodes: per-dim sdot {cov.sdot_per_dim:.3f}, "
                      f"s {cov.s_per_dim:.3f}; L1 sdot {cov.sdot_l1:.3f}, s {cov.s_l1:.3f}")
                summary_path.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0
