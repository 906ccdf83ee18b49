"""``ssp-gym upgrade-files``: policy files and dynamics checkpoints rewritten in the current
format (the tensors unchanged).

The handler imports torch and the file formats when it runs (start-up time of every
``ssp-gym`` command).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import gymnasium as gym  # (imported by ``import ssp_gym`` already, which registers the ids)

from ssp_gym.cli.args import add_overwrite
from ssp_gym.outputs import check_output_dir, write_text_atomic
from ssp_gym.policies.pretrained import env_id_of  # standard library only

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``upgrade-files`` to the ``ssp-gym`` parser."""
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
    add_overwrite(u, "with --out-dir: replace files of the same names there")
    u.set_defaults(func=_upgrade)


def _upgrade(args: argparse.Namespace) -> int:
    # (here, not at the top: start-up time, torch)
    from ssp_gym.dynamics.model import upgrade_checkpoint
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
    env = gym.make(env_id)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _is_policy_file(path: Any) -> bool:
    """Whether ``path`` is a policy file (else it is read as a dynamics checkpoint, which
    says what is wrong if it is neither)."""
    import torch  # (start-up time)

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on a file that is not its own
        raise ValueError(f"{path} is not a readable policy file or dynamics checkpoint "
                         f"({type(exc).__name__}: {exc})") from exc
    return isinstance(payload, dict) and "meta" in payload


def _env_from_name(path: Any) -> str | None:
    """``SSP/<Task>-v0`` of a file named ``<algo>-<Task>.pt`` (the shipped policies), else
    ``None`` (the file must then record its env, or --env name it)."""
    from ssp_gym.policies.registry import ALGOS  # (start-up time: the policies)

    algo, _, task = path.stem.partition("-")
    if algo in ALGOS and task and "-" not in task and env_id_of(task) in gym.registry:
        return env_id_of(task)
    return None
