"""``ssp-gym render-docs``: the environment package's command (``demo`` is in
:mod:`ssp_gym.demo_cli`, since it also runs the safety layer)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

#: Task ids and the file names of their README images.
DOC_IMAGES: dict[str, str] = {
    "SSP/NeedleReach-v0": "needle_reach.png",
    "SSP/NeedlePick-v0": "needle_pick.png",
    "SSP/GauzeRetrieve-v0": "gauze_retrieve.png",
    "SSP/PegTransfer-v0": "peg_transfer.png",
    "SSP/PathFollow-v0": "path_follow.png",
}


def register(subparsers: Any) -> None:
    """Add the ``render-docs`` subcommand to the ``ssp-gym`` parser."""
    docs = subparsers.add_parser(
        "render-docs",
        help="write one small PNG per task for the README",
        description="Render every task (320x240, default zones drawn) into a folder of PNGs.",
    )
    docs.add_argument(
        "--out-dir", type=Path, default=Path("docs/images"), help="folder for the PNGs"
    )
    docs.add_argument("--seed", type=int, default=1, help="episode seed")
    docs.set_defaults(func=render_docs_command)


def _save_png(frame: np.ndarray, path: Path) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame).save(path, optimize=True)


def _expert_episode(env: Any, seed: int, snapshot_step: int | None = None) -> dict[str, Any]:
    """Run one expert episode; returns success, collision count, steps and a frame."""
    obs, _ = env.reset(seed=seed)
    frame = None
    collisions = 0
    steps = 0
    info: dict[str, Any] = {}
    while True:
        obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
        steps += 1
        collisions += int(info["collision"])
        if snapshot_step is not None and steps == snapshot_step:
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
    """Handler of ``ssp-gym render-docs``."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401  (registers the ids)

    for env_id, name in DOC_IMAGES.items():
        kwargs: dict[str, Any] = {"nogo": "sphere", "render_mode": "rgb_array"}
        if env_id == "SSP/PathFollow-v0":
            kwargs["path"] = "circular"
        env = gym.make(env_id, **kwargs)
        try:
            result = _expert_episode(env, args.seed, snapshot_step=20)
        finally:
            env.close()
        path = args.out_dir / name
        _save_png(result["frame"], path)
        print(f"{env_id}: {path} ({path.stat().st_size // 1024} KiB)")
    return 0
