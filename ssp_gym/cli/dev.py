"""``ssp-gym dev ...``: the developer commands, which a user of ssp-gym never needs.

They maintain the repository itself (today ``ssp-gym dev render-docs``, the README's task
pictures), so they sit under one ``dev`` command: ``ssp-gym --help`` shows them as a single
line, ``ssp-gym dev --help`` lists them. The handlers import PIL and the envs when they run
(start-up time of every ``ssp-gym`` command).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym  # (imported by ``import ssp_gym`` already, which registers the ids)
import numpy as np

from ssp_gym.cli.args import add_overwrite, add_seed
from ssp_gym.outputs import atomic_write, check_output_dir, check_output_file

#: Task ids and the file names of their README images.
DOC_IMAGES: dict[str, str] = {
    "SSP/NeedleReach-v0": "needle_reach.png",
    "SSP/NeedlePick-v0": "needle_pick.png",
    "SSP/GauzeRetrieve-v0": "gauze_retrieve.png",
    "SSP/PegTransfer-v0": "peg_transfer.png",
    "SSP/PathFollow-v0": "path_follow.png",
    "SSP/NeedleRegrasp-v0": "needle_regrasp.png",
    "SSP/BiPegTransfer-v0": "bi_peg_transfer.png",
}
#: Expert step whose frame is saved (the two-arm tasks: the first step both arms hold).
SNAPSHOT_STEP = 20


def register(subparsers: Any) -> None:
    """Add ``dev`` and its subcommands to the ``ssp-gym`` parser."""
    dev = subparsers.add_parser(
        "dev",
        help="developer tools (the README's pictures); not needed to use ssp-gym",
        description="Commands that maintain the ssp-gym repository itself.",
    )
    commands = dev.add_subparsers(dest="dev_command", metavar="COMMAND")
    docs = commands.add_parser(
        "render-docs",
        help="write one small PNG per task for the README",
        description="Render every task (320x240, default zones drawn) into a folder of PNGs.",
    )
    docs.add_argument(
        "--out-dir", type=Path, default=Path("docs/images"), help="folder for the PNGs"
    )
    add_seed(docs, 1, "episode seed")
    add_overwrite(docs, "replace the PNGs --out-dir holds (to regenerate the README's)")
    docs.set_defaults(func=render_docs_command)


def _save_png(frame: np.ndarray, path: Path) -> None:
    from PIL import Image  # (start-up time)

    with atomic_write(path) as tmp:
        Image.fromarray(frame).save(tmp, format="PNG", optimize=True)


def _both_hold(info: dict[str, Any]) -> bool:
    return bool(np.all(info.get("grasped", False)))


def _expert_episode(env: Any, seed: int, snapshot_step: int | None = None,
                    snapshot_when: Any = None) -> dict[str, Any]:
    """Run one expert episode; returns success, collision count, steps and a frame: the one
    after step ``snapshot_step``, or after the first step whose info passes ``snapshot_when``,
    else the last."""
    obs, _ = env.reset(seed=seed)
    frame = None
    collisions = 0
    steps = 0
    info: dict[str, Any] = {}
    while True:
        obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
        steps += 1
        collisions += int(info["collision"])
        if frame is None and (steps == snapshot_step
                              or (snapshot_when is not None and snapshot_when(info))):
            frame = env.render()
        if terminated or truncated:
            break
    if frame is None:
        frame = env.render()
    return {
        "success": bool(info["is_success"]),
        "collisions": collisions,
        "steps": steps,
        "min_margin": info["safe_margin"],
        "frame": frame,
    }


def render_docs_command(args: argparse.Namespace) -> int:
    """Handler of ``ssp-gym dev render-docs``."""
    check_output_dir(args.out_dir, flag="--out-dir")  # every file before any episode
    for name in DOC_IMAGES.values():
        check_output_file(args.out_dir / name, overwrite=args.overwrite, flag="--out-dir file")
    for env_id, name in DOC_IMAGES.items():
        kwargs: dict[str, Any] = {"nogo": "sphere", "render_mode": "rgb_array"}
        if env_id == "SSP/PathFollow-v0":
            kwargs["path"] = "circular"
        env = gym.make(env_id, **kwargs)
        two_arms = getattr(env.unwrapped, "n_arms", 1) > 1
        try:
            result = _expert_episode(env, args.seed, None if two_arms else SNAPSHOT_STEP,
                                     _both_hold if two_arms else None)
        finally:
            env.close()
        path = args.out_dir / name
        _save_png(result["frame"], path)
        print(f"{env_id}: {path} ({path.stat().st_size // 1024} KiB)")
    return 0
