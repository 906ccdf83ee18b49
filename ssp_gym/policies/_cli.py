"""``ssp-gym train`` and ``ssp-gym evaluate`` (policies)."""

from __future__ import annotations

import argparse
import json

from ssp_gym.cli import nogo_arg

__all__ = ["register"]

_TRAIN_ALGOS = ("dex", "dp", "bc", "sac", "ddpg", "td3", "clf")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _dims(text: str) -> tuple[int, ...]:
    try:
        dims = tuple(int(v) for v in text.split(","))
    except ValueError:
        dims = ()
    if not dims or min(dims) < 1:
        raise argparse.ArgumentTypeError(f"must be positive integers separated by commas, got "
                                         f"{text!r}")
    return dims


#: ``ssp-gym train`` options of the diffusion policy -> DiffusionConfig field.
_DP_OPTIONS = {"n_obs": "n_obs", "horizon": "horizon", "n_action": "n_action",
               "denoiser": "denoiser", "down_dims": "down_dims", "cond_hidden": "cond_hidden",
               "inference_steps": "inference_steps", "eta": "eta", "idle_tail": "idle_tail",
               "dp_batch_size": "batch_size", "dp_lr": "lr"}


def _add_dp_args(p: argparse.ArgumentParser) -> None:
    dp = p.add_argument_group("diffusion policy (--algo dp only; defaults: Chi et al.'s horizons)")
    dp.add_argument("--n-obs", type=_positive, default=None,
                    help="observation horizon: states the policy is conditioned on (default 2)")
    dp.add_argument("--horizon", type=_positive, default=None,
                    help="prediction horizon: actions sampled at once (default 16)")
    dp.add_argument("--n-action", type=_positive, default=None,
                    help="action horizon: actions executed before sampling again (default 8)")
    dp.add_argument("--denoiser", choices=("unet", "mlp"), default=None,
                    help="denoiser network: 1-D conv U-Net with FiLM (default) or MLP")
    dp.add_argument("--down-dims", type=_dims, default=None,
                    help="U-Net channels per level (default 16,32)")
    dp.add_argument("--cond-hidden", type=_dims, default=None,
                    help="U-Net: widths of an MLP encoding the observations before FiLM, e.g. "
                    "128,128 (default: none)")
    dp.add_argument("--inference-steps", type=_positive, default=None,
                    help="denoising steps per sample (default 10; 100 with --eta 1 is DDPM)")
    dp.add_argument("--eta", type=float, default=None,
                    help="DDIM stochasticity in [0, 1] (default 0)")
    dp.add_argument("--idle-tail", type=_non_negative, default=None,
                    help="train on the steps up to N after the expert's last move in each "
                    "demonstration (default 16; a large N keeps every step)")
    dp.add_argument("--dp-batch-size", type=_positive, default=None,
                    help="samples per gradient step (default 64)")
    dp.add_argument("--dp-lr", type=float, default=None,
                    help="peak AdamW learning rate (default 1e-3)")


def _dp_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The DiffusionConfig overrides given on the command line (refused for other algos)."""
    given = {field: getattr(args, opt) for opt, field in _DP_OPTIONS.items()
             if getattr(args, opt, None) is not None}
    if given and args.algo != "dp":
        flags = ", ".join("--" + opt.replace("_", "-") for opt in _DP_OPTIONS
                          if getattr(args, opt, None) is not None)
        raise SystemExit(f"ssp-gym train: {flags} only apply to --algo dp")
    return given


def _add_env_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", required=True, help="SSP env id, e.g. SSP/NeedleReach-v0")
    p.add_argument("--nogo", type=nogo_arg, default=None,
                   help="no-go zones: none, sphere, cylinder or a JSON dict/list")
    p.add_argument("--safety", action="store_true",
                   help="run under SafetyFilterWrapper (needs --nogo)")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train`` and ``evaluate`` to the ``ssp-gym`` parser."""
    p = subparsers.add_parser(
        "train",
        help="train a policy (DEX, diffusion, BC, SAC, DDPG, TD3; CLF needs no training)",
        description="Train a policy on an SSP task; writes OUT/policy.pt, checkpoints, "
        "TensorBoard logs (OUT/tb), evaluations.json and summary.json. An RL training that "
        "was cut off continues from OUT/resume.pt when started again with the same settings.",
    )
    p.add_argument("--algo", required=True, choices=_TRAIN_ALGOS)
    _add_env_args(p)
    p.add_argument("--steps", type=_positive, default=None,
                   help="env steps (RL, default 100000) or gradient steps (bc: 4000, dp: 20000)")
    p.add_argument("--demos", type=_positive, default=100,
                   help="expert demonstrations to use (collected when missing); default 100")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output directory (default runs/<algo>-<task>)")
    p.add_argument("--eval-every", type=_non_negative, default=10_000,
                   help="evaluate every N steps (0: never)")
    p.add_argument("--eval-episodes", type=_non_negative, default=10)
    p.add_argument("--final-episodes", type=_non_negative, default=20,
                   help="episodes of the final evaluation (0: skip)")
    p.add_argument("--checkpoint-every", type=_non_negative, default=50_000)
    p.add_argument("--resume-every", type=_non_negative, default=10_000,
                   help="RL: save the training state (OUT/resume.pt) every N env steps, so a "
                   "run that is cut off continues when started again (0: never)")
    p.add_argument("--no-resume", action="store_true",
                   help="RL: ignore (and delete) OUT/resume.pt and start afresh")
    p.add_argument("--demo-root", default=None, help="Minari dataset root")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=_non_negative, default=1,
                   help="torch CPU threads (default 1, fastest for these small nets; 0: torch's "
                   "default)")
    _add_dp_args(p)
    p.set_defaults(func=_train)

    e = subparsers.add_parser(
        "evaluate", help="evaluate a trained policy (success, collisions, margins)",
        description="Roll out a policy file and print success with and without violation, "
        "the collision rate and the minimum safe margins.",
    )
    e.add_argument("--policy", required=True, help="policy file (OUT/policy.pt)")
    e.add_argument("--algo", default=None, choices=_TRAIN_ALGOS,
                   help="expected algorithm (checked against the file)")
    _add_env_args(e)
    e.add_argument("--episodes", type=_positive, default=20)
    e.add_argument("--seed", type=int, default=10_000, help="reset seed of the first episode")
    e.add_argument("--json", action="store_true", help="print JSON instead of a table")
    e.set_defaults(func=_evaluate)


def _train(args: argparse.Namespace) -> int:
    from ssp_gym.policies.training import train_policy

    out = args.out or f"runs/{args.algo}-{args.env.split('/')[-1]}"
    res = train_policy(
        args.algo, args.env, nogo=args.nogo, safety=args.safety, steps=args.steps,
        demos=args.demos, seed=args.seed, out=out, eval_every=args.eval_every,
        eval_episodes=args.eval_episodes, checkpoint_every=args.checkpoint_every,
        final_episodes=args.final_episodes, demo_root=args.demo_root,
        progress=not args.no_progress, threads=args.threads or None,
        resume_every=args.resume_every, resume=not args.no_resume,
        algo_kwargs=_dp_kwargs(args) or None,
    )
    print(f"wrote {res.out / 'policy.pt'} ({res.wall_seconds:.1f} s, "
          f"{res.seconds_per_10k_steps:.1f} s per 10k steps)")
    if res.final:
        print(f"final success {res.final['success']:.3f}, success w/o violation "
              f"{res.final['success_no_violation']:.3f}, collision rate "
              f"{res.final['collision_rate']:.3f}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    import torch

    from ssp_gym.policies.evaluation import evaluate_policy, load_policy, make_env

    torch.set_num_threads(1)  # one rollout of small nets: extra threads only add overhead
    policy = load_policy(args.policy, args.algo)
    env = make_env(args.env, args.nogo, args.safety)
    try:
        res = evaluate_policy(policy, env, args.episodes, seed=args.seed)
    finally:
        env.close()
    print(json.dumps(res.as_dict()) if args.json else res.summary())
    return 0
