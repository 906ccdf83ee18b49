"""``ssp-gym demo`` and ``ssp-gym render-docs``: the environment package's commands."""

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
    """Add the ``demo`` and ``render-docs`` subcommands to the ``ssp-gym`` parser."""
    demo = subparsers.add_parser(
        "demo",
        help="run one NeedlePick episode with a cylinder no-go zone and save a picture",
        description=(
            "Run one SSP/NeedlePick-v0 episode with the default cylinder no-go zone, driven by "
            "the scripted expert (which ignores the zone), print whether it succeeded and how "
            "many control steps collided, and write a PNG of the scene."
        ),
    )
    demo.add_argument("--out", type=Path, default=Path("ssp_demo.png"), help="PNG path to write")
    demo.add_argument("--seed", type=int, default=0, help="episode seed")
    demo.set_defaults(func=demo_command)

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


def demo_command(args: argparse.Namespace) -> int:
    """Handler of ``ssp-gym demo``."""
    import gymnasium as gym

    import ssp_gym  # noqa: F401  (registers the ids)

    env = gym.make("SSP/NeedlePick-v0", nogo="cylinder", render_mode="rgb_array")
    try:
        result = _expert_episode(env, args.seed, snapshot_step=25)
        zone = env.unwrapped.zones[0]
    finally:
        env.close()
    _save_png(result["frame"], args.out)
    print(f"SSP/NeedlePick-v0, nogo='cylinder', seed {args.seed}, scripted expert")
    print(f"  zone:       {zone!r}")
    print(f"  success:    {result['success']}")
    print(f"  collisions: {result['collisions']} of {result['steps']} control steps")
    print(f"  picture:    {args.out}")
    return 0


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
