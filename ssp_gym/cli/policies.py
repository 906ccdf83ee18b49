"""``ssp-gym train`` and ``ssp-gym evaluate`` (policies)."""

from __future__ import annotations

import argparse
import json
import shlex
from collections.abc import Mapping
from typing import Any

from ssp_gym.cli_args import (
    DEVICE_HELP,
    device_arg,
    fraction,
    json_dumps,
    layer_widths,
    nogo_arg,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    positive_widths,
)
from ssp_gym.policies.chunks import DEPARTURE_THRESHOLD  # numpy only: cheap at start-up

__all__ = ["register", "train_command"]

_TRAIN_ALGOS = ("dex", "dp", "bc", "sac", "ddpg", "td3", "clf", "ppo")
#: Algorithms whose policy file ``--sb3-zip`` / ``export`` turn into an SB3 model zip.
_SB3_ZIP_ALGOS = ("sac", "ddpg", "td3", "dex", "ppo")

# the shared argument types (ssp_gym.cli_args) under this module's short names
_positive = positive_int
_non_negative = non_negative_int




#: ``ssp-gym train`` options of the diffusion policy -> DiffusionConfig field.
_DP_OPTIONS = {"n_obs": "n_obs", "horizon": "horizon", "n_action": "n_action",
               "denoiser": "denoiser", "down_dims": "down_dims", "cond_hidden": "cond_hidden",
               "inference_steps": "inference_steps", "eta": "eta", "idle_tail": "idle_tail",
               "dp_batch_size": "batch_size", "dp_lr": "lr", "goal_relative": "goal_relative",
               "activation": "activation", "gripper_entry": "gripper_entry",
               "departure_threshold": "departure_threshold"}


def _entry_or_none(text: str) -> int | str:
    """``--gripper-entry``: an action index >= 0, or the string ``"none"`` (``None`` would read
    as "not given"; :func:`_dp_kwargs` turns it into ``None``)."""
    if text.strip().lower() == "none":
        return "none"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an action index >= 0 or 'none', got "
                                         f"{text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an action index >= 0 or 'none', got {value}")
    return value


def _positive_or_none(text: str) -> float | str:
    """``--departure-threshold``: a positive number, or ``"none"`` (turned into ``None`` by
    :func:`_dp_kwargs`)."""
    if text.strip().lower() == "none":
        return "none"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got "
                                         f"{text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got {value}")
    return value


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
    dp.add_argument("--down-dims", type=positive_widths, default=None,
                    help="U-Net channels per level (default 16,32)")
    dp.add_argument("--cond-hidden", type=layer_widths, default=None,
                    help="U-Net: widths of an MLP encoding the observations before FiLM "
                    "(default 256,256; 0 for none)")
    dp.add_argument("--inference-steps", type=_positive, default=None,
                    help="denoising steps per sample (default 10; 100 with --eta 1 is DDPM)")
    dp.add_argument("--eta", type=fraction, default=None,
                    help="DDIM stochasticity in [0, 1] (default 0)")
    dp.add_argument("--idle-tail", type=_non_negative, default=None,
                    help="train on the steps up to N after the expert's last move in each "
                    "demonstration (default 16; a large N keeps every step)")
    dp.add_argument("--dp-batch-size", type=_positive, default=None,
                    help="samples per gradient step (default 64)")
    dp.add_argument("--dp-lr", type=positive_float, default=None,
                    help="peak AdamW learning rate (default 1e-3)")
    dp.add_argument("--goal-relative", action=argparse.BooleanOptionalAction, default=None,
                    help="condition on desired_goal - achieved_goal as well as the observation "
                    "and goal (default: on)")
    dp.add_argument("--activation", choices=("mish", "silu"), default=None,
                    help="U-Net activation (default mish, Chi et al.'s; silu is cheaper on CPU)")
    dp.add_argument("--gripper-entry", type=_entry_or_none, default=None,
                    help="action entry whose sign changes (open/close) are executed only from a "
                    "chunk sampled at the current state (default 4, the SSP jaw; none: every "
                    "chunk runs unchanged)")
    dp.add_argument("--departure-threshold", type=_positive_or_none, default=None,
                    help="drop the queued chunk and sample at the state reached when the tool "
                    "departs from what the last action should have reached by more than this "
                    f"fraction of a full action step (default {DEPARTURE_THRESHOLD}; none: "
                    "never), e.g. where a safety layer changed the action")


#: ``ssp-gym train`` options of DEX -> DEXPolicy constructor argument.
_DEX_OPTIONS = {"updates_per_episode": "updates_per_episode",
                "expert_neighbours": "expert_neighbours"}


def _add_dex_args(p: argparse.ArgumentParser) -> None:
    dex = p.add_argument_group("DEX (--algo dex only)")
    dex.add_argument("--updates-per-episode", type=positive_float, default=None,
                     help="gradient updates per collected 100-step episode (default 40, the "
                     "original DEX's; 100: one per env step)")
    dex.add_argument("--expert-neighbours", choices=("minibatch", "all"), default=None,
                     help="where the kNN expert's neighbours come from: every demonstration "
                     "(KD-tree, default) or a demonstration minibatch (the original's)")


#: The off-policy algorithms' buffer option (option -> make_sb3 keyword).
_STORE_OPTIONS = {"store_action": "store_action"}
#: The algorithms with a replay buffer, which ``--store-action`` applies to.
_OFF_POLICY = ("dex", "sac", "ddpg", "td3")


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
    if args.algo not in _OFF_POLICY:
        raise ValueError(f"--store-action only applies to --algo {', '.join(_OFF_POLICY)} "
                         "(a replay buffer)")
    return {"store_action": args.store_action}


#: PPO-Lagrangian options of ``ssp-gym train --algo ppo`` (option -> train_ppo keyword).
_LAG_OPTIONS = {"cost_limit": "cost_limit", "lagrangian_lr": "lagrangian_lr"}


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
    return _given_options(args, _LAG_OPTIONS, "ppo")


def _dex_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The DEX overrides given on the command line (refused for other algos)."""
    return _given_options(args, _DEX_OPTIONS, "dex")


def _dp_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The DiffusionConfig overrides given on the command line (refused for other algos)."""
    given = {field: None if getattr(args, opt) == "none" else getattr(args, opt)
             for opt, field in _DP_OPTIONS.items() if getattr(args, opt, None) is not None}
    if given and args.algo != "dp":
        flags = ", ".join("--" + opt.replace("_", "-") for opt in _DP_OPTIONS
                          if getattr(args, opt, None) is not None)
        raise ValueError(f"{flags} only apply to --algo dp")
    return given


#: The constructor keywords ``ssp-gym train`` can set, per algorithm (option -> keyword).
_ALGO_OPTIONS: dict[str, Mapping[str, str]] = {
    "dp": _DP_OPTIONS, "dex": {**_DEX_OPTIONS, **_STORE_OPTIONS}, "ppo": _LAG_OPTIONS,
    **{algo: _STORE_OPTIONS for algo in ("sac", "ddpg", "td3")}}


def train_command(summary: Mapping[str, Any]) -> str:
    """The ``ssp-gym train`` command line of the run whose ``summary.json`` is ``summary``.

    Rebuilt from the settings the summary records (algorithm, env, zones, safety, budget,
    demonstrations, seed and the diffusion-policy options), i.e. everything that decides the
    trained policy; output, logging, resume and device options are left out (a seed
    reproduces a CPU's file bit for bit and a GPU's statistically, :mod:`ssp_gym.devices`).

    Raises:
        ValueError: the summary lacks the algorithm or env, or records constructor arguments
            (``algo_kwargs``) that no ``ssp-gym train`` option sets (a run made from Python).
    """
    try:
        parts = ["ssp-gym", "train", "--algo", str(summary["algo"]), "--env",
                 str(summary["env_id"])]
    except KeyError as exc:
        raise ValueError(f"a training summary.json must record {exc}") from None
    if summary.get("nogo") is not None:
        nogo = summary["nogo"]
        parts += ["--nogo", nogo if isinstance(nogo, str) else json.dumps(nogo)]
    if summary.get("safety"):
        parts.append("--safety")
    for key in ("steps", "demos", "recovery_demos", "seed"):
        if summary.get(key) is not None:
            parts += ["--" + key.replace("_", "-"), str(summary[key])]
    if summary.get("tf32"):  # it changes the numbers on a GPU; the device itself does not
        parts.append("--tf32")
    algo = str(summary["algo"])
    options = _ALGO_OPTIONS.get(algo, {})
    option_of = {field: opt for opt, field in options.items()}
    extra = summary.get("algo_kwargs") or {}
    unknown = sorted(set(extra) - set(option_of))
    if unknown:
        settable = (f"--algo {algo} sets only {sorted(option_of)}" if option_of
                    else f"--algo {algo} sets none")
        raise ValueError(f"the run's algo_kwargs {unknown} have no ssp-gym train option "
                         f"({settable}): a run made from Python is rerun from Python")
    for field_name, value in sorted(extra.items()):
        flag = "--" + option_of[field_name].replace("_", "-")
        if isinstance(value, bool):
            parts.append(flag if value else "--no-" + flag[2:])
        elif value is None:
            parts += [flag, "none"]
        elif isinstance(value, (list, tuple)):
            parts += [flag, ",".join(str(v) for v in value)]
        else:
            parts += [flag, str(value)]
    return shlex.join(parts)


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
        help="train a policy (DEX, diffusion, BC, SAC, DDPG, TD3, PPO; CLF needs no training)",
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
    p.add_argument("--recovery-demos", type=_non_negative, default=0,
                   help="bc, dp: this many more expert-labelled episodes from perturbed states "
                   "under the safety layer (ssp_gym.policies.demos.recovery_demonstrations); "
                   "default 0")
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
                   help="RL: ignore OUT/resume.pt and start afresh (with --overwrite: OUT "
                   "holds files of the interrupted run)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace what OUT holds (a finished run, files of another one); the "
                   "new run is swapped in only once complete, so a failed one keeps the old")
    p.add_argument("--demo-root", default=None, help="Minari dataset root")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--n-envs", type=_positive, default=1,
                   help="RL: envs collecting side by side (dex, sac, ddpg, td3: an SB3 VecEnv; "
                   "ppo: sub-envs stepped together, the batched filter with --safety); default 1")
    p.add_argument("--vec-env", choices=("subproc", "dummy"), default="subproc",
                   help="with --n-envs > 1: one process per env (subproc, default) or all in "
                   "this process (dummy)")
    p.add_argument("--threads", type=_non_negative, default=1,
                   help="torch CPU threads (default 1, fastest for these small nets; 0: torch's "
                   "default)")
    p.add_argument("--device", type=device_arg, default="auto", help=DEVICE_HELP)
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
    x.add_argument("--overwrite", action="store_true", help="replace an existing zip")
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
    e.add_argument("--algo", default=None, choices=_TRAIN_ALGOS,
                   help="expected algorithm (checked against the file)")
    _add_env_args(e)
    e.add_argument("--episodes", type=_positive, default=20)
    e.add_argument("--seed", type=int, default=10_000, help="reset seed of the first episode")
    e.add_argument("--json", action="store_true",
                   help="print JSON instead of a table (strict JSON: an infinite margin, i.e. "
                   "no zone, is null)")
    e.add_argument("--allow-other-task", action="store_true",
                   help="evaluate a policy file on another task than the one it records "
                   "(refused by default; the spaces must fit either way)")
    e.set_defaults(func=_evaluate)

    u = subparsers.add_parser(
        "upgrade-files", help="rewrite policy files and dynamics checkpoints in the current "
        "format (tensors unchanged)",
        description="Rewrite version-1 policy files and dynamics checkpoints (or current ones) "
        "in the current format: the tensors byte for byte as stored, the metadata unchanged, "
        "plus the identity (task, env id, spaces, ssp-gym version) and the checksum. Policy "
        "files need --env unless they are named <algo>-<Task>.pt (as the shipped ones); "
        "checkpoints record their env. Writes to --out-dir, or over the files with "
        "--in-place.",
    )
    u.add_argument("files", nargs="+", help="policy files (.pt) and dynamics checkpoints")
    u.add_argument("--env", default=None,
                   help="env id the policy files were trained on (default: from the file or "
                   "its <algo>-<Task>.pt name)")
    where = u.add_mutually_exclusive_group(required=True)
    where.add_argument("--out-dir", default=None, help="folder for the upgraded files")
    where.add_argument("--in-place", action="store_true", help="rewrite the files themselves")
    u.add_argument("--overwrite", action="store_true",
                   help="with --out-dir: replace files of the same names there")
    u.set_defaults(func=_upgrade)


def _train(args: argparse.Namespace) -> int:
    from ssp_gym.policies.training import train_policy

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
        from ssp_gym.policies.sb3 import export_sb3_zip

        # (OUT was checked before the training: this run's own, new zip)
        zipped = export_sb3_zip(res.out / "policy.pt", res.out / "model.zip", overwrite=True)
        print(f"wrote {zipped}")
    if res.final:
        print(f"final success {res.final['success']:.3f}, success w/o violation "
              f"{res.final['success_no_violation']:.3f}, collision rate "
              f"{res.final['collision_rate']:.3f}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    import torch

    from ssp_gym.policies.evaluation import (
        evaluate_policy,
        for_safety_layer,
        load_policy,
        make_env,
    )

    torch.set_num_threads(1)  # one rollout of small nets: extra threads only add overhead
    if args.pretrained is not None:
        from ssp_gym.policies.pretrained import load_pretrained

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
    from ssp_gym.policies.sb3 import export_sb3_zip

    print(f"wrote {export_sb3_zip(args.policy, args.out, overwrite=args.overwrite)}")
    return 0


def _upgrade(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ssp_gym.dynamics.model import upgrade_checkpoint
    from ssp_gym.outputs import check_output_dir
    from ssp_gym.policies.base import upgrade_policy_file

    files = [Path(f) for f in args.files]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"no such file: {', '.join(missing)}")
    if args.in_place and args.overwrite:
        raise ValueError("--overwrite goes with --out-dir (--in-place rewrites the files)")
    out_dir = None if args.in_place else check_output_dir(args.out_dir, flag="--out-dir")
    for src in files:
        dst = src if out_dir is None else out_dir / src.name
        overwrite = args.in_place or args.overwrite
        if _is_policy_file(src):
            env_id = args.env or _env_from_name(src)
            upgrade_policy_file(src, dst, env_id, overwrite=overwrite)
        else:
            upgrade_checkpoint(src, dst, spaces=_env_spaces, overwrite=overwrite)
        print(f"wrote {dst}")
        if _update_summary_bytes(dst):
            print(f"  updated its size in {dst.parent / 'summary.json'}")
    return 0


def _update_summary_bytes(path: Any) -> bool:
    """Set ``"bytes"`` of the entries for ``path`` in the ``summary.json`` beside it (the
    shipped folders record each file's size); ``True`` when one was updated."""
    import json

    from ssp_gym.outputs import write_text_atomic

    summary = path.parent / "summary.json"
    if not summary.is_file():
        return False
    data = json.loads(summary.read_text())
    changed = False

    def visit(node: Any) -> None:
        nonlocal changed
        if isinstance(node, dict):
            if node.get("file") == path.name and "bytes" in node:
                node["bytes"] = path.stat().st_size
                changed = True
            for value in node.values():
                visit(value)

    visit(data)
    if changed:  # the layout make-pretrained writes
        write_text_atomic(summary, json.dumps(data, indent=1, sort_keys=True) + "\n")
    return changed


def _env_spaces(env_id: str) -> tuple[Any, Any]:
    """``(observation_space, action_space)`` of the registered env ``env_id``."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401  (registers the ids)

    env = gym.make(env_id)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _is_policy_file(path: Any) -> bool:
    """Whether ``path`` is a policy file (else it is read as a dynamics checkpoint, which
    says what is wrong if it is neither)."""
    import torch

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on a file that is not its own
        raise ValueError(f"{path} is not a readable policy file or dynamics checkpoint "
                         f"({type(exc).__name__}: {exc})") from exc
    return isinstance(payload, dict) and "meta" in payload


def _env_from_name(path: Any) -> str | None:
    """``SSP/<Task>-v0`` of a file named ``<algo>-<Task>.pt`` (the shipped policies), else
    ``None`` (the file must then record its env, or --env name it)."""
    import ssp_gym  # noqa: F401  (registers the ids)
    from ssp_gym.policies.evaluation import ALGOS
    from ssp_gym.policies.pretrained import env_id_of

    algo, _, task = path.stem.partition("-")
    if algo in ALGOS and task and "-" not in task:
        import gymnasium as gym

        if env_id_of(task) in gym.registry:
            return env_id_of(task)
    return None
