"""``ssp-gym train``, ``ssp-gym export`` and ``ssp-gym evaluate`` (policies).

Which options set which constructor keyword of an algorithm is
:mod:`ssp_gym.policies.train_options` (also used to write a run's command line back). The
handlers import torch, SB3 and the policies when they run, not at the top, so that building
the parser (every ``ssp-gym`` start, ``--help`` included) does not load them.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping

from ssp_gym.cli.args import (
    action_index_or_none,
    add_device,
    add_no_progress,
    add_overwrite,
    add_seed,
    fraction,
    layer_widths,
    nogo_arg,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_float_or_none,
    positive_int,
    positive_widths,
)
from ssp_gym.outputs import json_dumps
from ssp_gym.policies.chunks import DEPARTURE_THRESHOLD  # numpy only: cheap at start-up
from ssp_gym.policies.train_options import (
    DEX_OPTIONS,
    DP_OPTIONS,
    LAGRANGIAN_OPTIONS,
    OFF_POLICY,
    TRAIN_ALGOS,
)

__all__ = ["register"]

#: Algorithms whose policy file ``--sb3-zip`` / ``export`` turn into an SB3 model zip.
_SB3_ZIP_ALGOS = ("sac", "ddpg", "td3", "dex", "ppo")


def _add_dp_args(p: argparse.ArgumentParser) -> None:
    dp = p.add_argument_group("diffusion policy (--algo dp only; defaults: Chi et al.'s horizons)")
    dp.add_argument("--n-obs", type=positive_int, default=None,
                    help="observation horizon: states the policy is conditioned on (default 2)")
    dp.add_argument("--horizon", type=positive_int, default=None,
                    help="prediction horizon: actions sampled at once (default 16)")
    dp.add_argument("--n-action", type=positive_int, default=None,
                    help="action horizon: actions executed before sampling again (default 8)")
    dp.add_argument("--denoiser", choices=("unet", "mlp"), default=None,
                    help="denoiser network: 1-D conv U-Net with FiLM (default) or MLP")
    dp.add_argument("--down-dims", type=positive_widths, default=None,
                    help="U-Net channels per level (default 16,32)")
    dp.add_argument("--cond-hidden", type=layer_widths, default=None,
                    help="U-Net: widths of an MLP encoding the observations before FiLM "
                    "(default 256,256; 0 for none)")
    dp.add_argument("--inference-steps", type=positive_int, default=None,
                    help="denoising steps per sample (default 10; 100 with --eta 1 is DDPM)")
    dp.add_argument("--eta", type=fraction, default=None,
                    help="DDIM stochasticity in [0, 1] (default 0)")
    dp.add_argument("--idle-tail", type=non_negative_int, default=None,
                    help="train on the steps up to N after the expert's last move in each "
                    "demonstration (default 16; a large N keeps every step)")
    dp.add_argument("--dp-batch-size", type=positive_int, default=None,
                    help="samples per gradient step (default 64)")
    dp.add_argument("--dp-lr", type=positive_float, default=None,
                    help="peak AdamW learning rate (default 1e-3)")
    dp.add_argument("--goal-relative", action=argparse.BooleanOptionalAction, default=None,
                    help="condition on desired_goal - achieved_goal as well as the observation "
                    "and goal (default: on)")
    dp.add_argument("--activation", choices=("mish", "silu"), default=None,
                    help="U-Net activation (default mish, Chi et al.'s; silu is cheaper on CPU)")
    dp.add_argument("--gripper-entry", type=action_index_or_none, default=None,
                    help="action entry whose sign changes (open/close) are executed only from a "
                    "chunk sampled at the current state (default 4, the SSP jaw; none: every "
                    "chunk runs unchanged)")
    dp.add_argument("--departure-threshold", type=positive_float_or_none, default=None,
                    help="drop the queued chunk and sample at the state reached when the tool "
                    "departs from what the last action should have reached by more than this "
                    f"fraction of a full action step (default {DEPARTURE_THRESHOLD}; none: "
                    "never), e.g. where a safety layer changed the action")


def _add_dex_args(p: argparse.ArgumentParser) -> None:
    dex = p.add_argument_group("DEX (--algo dex only)")
    dex.add_argument("--updates-per-episode", type=positive_float, default=None,
                     help="gradient updates per collected 100-step episode (default 40, the "
                     "original DEX's; 100: one per env step)")
    dex.add_argument("--expert-neighbours", choices=("minibatch", "all"), default=None,
                     help="where the kNN expert's neighbours come from: every demonstration "
                     "(KD-tree, default) or a demonstration minibatch (the original's)")


def _add_store_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--store-action", choices=("applied", "nominal"), default=None,
                   help="dex, sac, ddpg, td3 with --safety: the action the replay buffer keeps, "
                   "the agent's nominal one (default: the filter is part of the environment it "
                   "learns) or the filter's applied one "
                   "(ssp_gym.policies.dex.AppliedActionMixin)")


def _store_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """``--store-action`` when given (refused for algorithms without a replay buffer)."""
    if getattr(args, "store_action", None) is None:
        return {}
    if args.algo not in OFF_POLICY:
        raise ValueError(f"--store-action only applies to --algo {', '.join(OFF_POLICY)} "
                         "(a replay buffer)")
    return {"store_action": args.store_action}


def _add_lagrangian_args(p: argparse.ArgumentParser) -> None:
    lag = p.add_argument_group("PPO-Lagrangian (--algo ppo only)")
    lag.add_argument("--cost-limit", type=non_negative_float, default=None,
                     help="train PPO-Lagrangian: the reward less lambda x info['cost'], lambda "
                     "raised by dual ascent while the mean episode cost exceeds this limit "
                     "(colliding steps per episode; 0: none allowed)")
    lag.add_argument("--lagrangian-lr", type=positive_float, default=None,
                     help="step size of the multiplier's update per rollout (default 0.05)")


def _given_options(args: argparse.Namespace, options: Mapping[str, str], algo: str
                   ) -> dict[str, object]:
    """The ``options`` (option -> keyword) given on the command line; ``ValueError`` naming
    them when ``--algo`` is not ``algo``."""
    given = {field: getattr(args, opt) for opt, field in options.items()
             if getattr(args, opt, None) is not None}
    if given and args.algo != algo:
        flags = " and ".join("--" + opt.replace("_", "-") for opt in options)
        raise ValueError(f"{flags} only apply to --algo {algo}")
    return given


def _lagrangian_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The PPO-Lagrangian options given on the command line (refused for other algos)."""
    return _given_options(args, LAGRANGIAN_OPTIONS, "ppo")


def _dex_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The DEX overrides given on the command line (refused for other algos)."""
    return _given_options(args, DEX_OPTIONS, "dex")


def _dp_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The DiffusionConfig overrides given on the command line (refused for other algos)."""
    given = {field: None if getattr(args, opt) == "none" else getattr(args, opt)
             for opt, field in DP_OPTIONS.items() if getattr(args, opt, None) is not None}
    if given and args.algo != "dp":
        flags = ", ".join("--" + opt.replace("_", "-") for opt in DP_OPTIONS
                          if getattr(args, opt, None) is not None)
        raise ValueError(f"{flags} only apply to --algo dp")
    return given


def _add_env_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", required=True, help="SSP env id, e.g. SSP/NeedleReach-v0")
    p.add_argument("--nogo", type=nogo_arg, default=None,
                   help="no-go zones: none, sphere, cylinder or a JSON dict/list")
    p.add_argument("--safety", action="store_true",
                   help="run under SafetyFilterWrapper (needs --nogo)")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train``, ``export`` and ``evaluate`` to the ``ssp-gym`` parser."""
    p = subparsers.add_parser(
        "train",
        help="train a policy (DEX, diffusion, BC, SAC, DDPG, TD3, PPO; CLF needs no training)",
        description="Train a policy on an SSP task; writes OUT/policy.pt, checkpoints, "
        "TensorBoard logs (OUT/tb), evaluations.json and summary.json. An RL training that "
        "was cut off continues from OUT/resume.pt when started again with the same settings.",
    )
    p.add_argument("--algo", required=True, choices=TRAIN_ALGOS)
    _add_env_args(p)
    p.add_argument("--steps", type=positive_int, default=None,
                   help="env steps (RL, default 100000) or gradient steps (bc: 4000, dp: 20000)")
    p.add_argument("--demos", type=positive_int, default=100,
                   help="expert demonstrations to use (collected when missing); default 100")
    p.add_argument("--recovery-demos", type=non_negative_int, default=0,
                   help="bc, dp: this many more expert-labelled episodes from perturbed states "
                   "under the safety layer (ssp_gym.policies.demos.recovery_demonstrations); "
                   "default 0")
    add_seed(p)
    p.add_argument("--out", default=None, help="output directory (default runs/<algo>-<task>)")
    p.add_argument("--eval-every", type=non_negative_int, default=10_000,
                   help="evaluate every N steps (0: never)")
    p.add_argument("--eval-episodes", type=non_negative_int, default=10)
    p.add_argument("--final-episodes", type=non_negative_int, default=20,
                   help="episodes of the final evaluation (0: skip)")
    p.add_argument("--checkpoint-every", type=non_negative_int, default=50_000)
    p.add_argument("--resume-every", type=non_negative_int, default=10_000,
                   help="RL: save the training state (OUT/resume.pt) every N env steps, so a "
                   "run that is cut off continues when started again (0: never)")
    p.add_argument("--no-resume", action="store_true",
                   help="RL: ignore OUT/resume.pt and start afresh (with --overwrite: OUT "
                   "holds files of the interrupted run)")
    add_overwrite(p, "replace what OUT holds (a finished run, files of another one); the new "
                  "run is swapped in only once complete, so a failed one keeps the old")
    p.add_argument("--demo-root", default=None, help="Minari dataset root")
    add_no_progress(p)
    p.add_argument("--n-envs", type=positive_int, default=1,
                   help="RL: envs collecting side by side (dex, sac, ddpg, td3: an SB3 VecEnv; "
                   "ppo: sub-envs stepped together, the batched filter with --safety); default 1")
    p.add_argument("--vec-env", choices=("subproc", "dummy"), default="subproc",
                   help="with --n-envs > 1: one process per env (subproc, default) or all in "
                   "this process (dummy)")
    p.add_argument("--threads", type=non_negative_int, default=1,
                   help="torch CPU threads (default 1, fastest for these small nets; 0: torch's "
                   "default)")
    add_device(p)
    p.add_argument("--tf32", action="store_true",
                   help="let CUDA compute float32 products and convolutions in TF32 (faster, "
                   "less precise; default off, ssp_gym.devices)")
    p.add_argument("--sb3-zip", action="store_true",
                   help="SB3 algorithms: also write OUT/model.zip, which SB3's own SAC.load / "
                   "TD3.load / DDPG.load / PPO.load read (dex: TD3.load)")
    _add_dp_args(p)
    _add_dex_args(p)
    _add_store_args(p)
    _add_lagrangian_args(p)
    p.set_defaults(func=_train)

    x = subparsers.add_parser(
        "export", help="write an SB3 policy file as an SB3 model zip (SAC.load, PPO.load, ...)",
        description="Turn an SB3 policy file (sac, td3, ddpg, dex, ppo) into a zip that SB3's "
        "own <Algo>.load reads (networks and default settings, no replay buffer). The zip is "
        "cloudpickled as every SB3 zip; the policy file stays the safe format.",
    )
    x.add_argument("--policy", required=True, help="policy file (OUT/policy.pt)")
    x.add_argument("--out", required=True, help="zip to write (e.g. OUT/model.zip)")
    add_overwrite(x, "replace an existing zip")
    x.set_defaults(func=_export)

    e = subparsers.add_parser(
        "evaluate", help="evaluate a trained policy (success, collisions, margins)",
        description="Roll out a policy file (--policy) or a shipped pretrained policy "
        "(--pretrained) and print success with and without violation, the collision rate and "
        "the minimum safe margins.",
    )
    which = e.add_mutually_exclusive_group(required=True)
    which.add_argument("--policy", default=None, help="policy file (OUT/policy.pt)")
    which.add_argument("--pretrained", default=None, metavar="ALGO",
                       help="a shipped pretrained policy of the --env task instead: dex, dp or "
                       "bc (read from $SSP_GYM_PRETRAINED_DIR when set)")
    e.add_argument("--algo", default=None, choices=TRAIN_ALGOS,
                   help="expected algorithm (checked against the file)")
    _add_env_args(e)
    e.add_argument("--episodes", type=positive_int, default=20)
    add_seed(e, 10_000, "reset seed of the first episode")
    e.add_argument("--json", action="store_true",
                   help="print JSON instead of a table (strict JSON: an infinite margin, i.e. "
                   "no zone, is null)")
    e.add_argument("--allow-other-task", action="store_true",
                   help="evaluate a policy file on another task than the one it records "
                   "(refused by default; the spaces must fit either way)")
    e.set_defaults(func=_evaluate)


def _train(args: argparse.Namespace) -> int:
    from ssp_gym.policies.training import train_policy  # (start-up time: torch, SB3)

    if args.sb3_zip and args.algo not in _SB3_ZIP_ALGOS:  # refused before any training
        raise ValueError(f"--sb3-zip needs an SB3 algorithm {_SB3_ZIP_ALGOS}, not "
                         f"{args.algo!r}")
    out = args.out or f"runs/{args.algo}-{args.env.split('/')[-1]}"
    res = train_policy(
        args.algo, args.env, nogo=args.nogo, safety=args.safety, steps=args.steps,
        demos=args.demos, recovery_demos=args.recovery_demos, seed=args.seed, out=out,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes, checkpoint_every=args.checkpoint_every,
        final_episodes=args.final_episodes, demo_root=args.demo_root,
        progress=not args.no_progress, threads=args.threads or None,
        resume_every=args.resume_every, resume=not args.no_resume, n_envs=args.n_envs,
        overwrite=args.overwrite,
        vec_env=args.vec_env, algo_kwargs={**_dp_kwargs(args), **_dex_kwargs(args),
                                       **_lagrangian_kwargs(args), **_store_kwargs(args)} or None,
        device=args.device, tf32=args.tf32,
    )
    print(f"wrote {res.out / 'policy.pt'} ({res.wall_seconds:.1f} s on {res.device}, "
          f"{res.seconds_per_10k_steps:.1f} s per 10k steps)")
    if args.sb3_zip:
        from ssp_gym.policies.sb3 import export_sb3_zip  # (start-up time: SB3)

        # (OUT was checked before the training: this run's own, new zip)
        zipped = export_sb3_zip(res.out / "policy.pt", res.out / "model.zip", overwrite=True)
        print(f"wrote {zipped}")
    if res.final:
        print(f"final success {res.final['success']:.3f}, success w/o violation "
              f"{res.final['success_no_violation']:.3f}, collision rate "
              f"{res.final['collision_rate']:.3f}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    # (here, not at the top: start-up time, torch and the policies)
    import torch

    from ssp_gym.policies.evaluation import evaluate_policy, for_safety_layer, make_env
    from ssp_gym.policies.registry import load_policy

    torch.set_num_threads(1)  # one rollout of small nets: extra threads only add overhead
    if args.pretrained is not None:
        from ssp_gym.policies.pretrained import load_pretrained  # (start-up time)

        if args.algo is not None and args.algo != args.pretrained.lower():
            raise ValueError(f"--algo {args.algo} contradicts --pretrained {args.pretrained}; "
                             "--pretrained names the algorithm already")
        policy = load_pretrained(args.pretrained, args.env)
    else:
        # the file is read (and its checksum verified) before any env is made
        policy = load_policy(args.policy, args.algo, env=args.env,
                             allow_other_task=args.allow_other_task)
    env = make_env(args.env, args.nogo, args.safety)
    if args.safety:
        for_safety_layer(policy)
    try:
        res = evaluate_policy(policy, env, args.episodes, seed=args.seed,
                              allow_other_task=args.allow_other_task)
    finally:
        env.close()
    print(json_dumps(res.as_dict()) if args.json else res.summary())
    return 0


def _export(args: argparse.Namespace) -> int:
    from ssp_gym.policies.sb3 import export_sb3_zip  # (start-up time: SB3)

    print(f"wrote {export_sb3_zip(args.policy, args.out, overwrite=args.overwrite)}")
    return 0
