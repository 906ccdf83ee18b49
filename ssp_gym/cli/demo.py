"""``ssp-gym demo``: the scripted expert on NeedlePick with a cylinder zone, without and with the
safety layer, a picture of both runs and (``--video``) a side-by-side video.

The handler imports the zones, the safety layer, matplotlib and the video writer when it runs
(start-up time of every ``ssp-gym`` command).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym  # (imported by ``import ssp_gym`` already, which registers the ids)
import numpy as np

from ssp_gym.cli.args import add_overwrite, add_seed, positive_int
from ssp_gym.outputs import atomic_write, check_output_file

#: Camera size (pixels) of the video panels.
VIDEO_WIDTH, VIDEO_HEIGHT = 256, 192


def register(subparsers: Any) -> None:
    """Add the ``demo`` subcommand."""
    demo = subparsers.add_parser(
        "demo",
        help="one NeedlePick episode with a cylinder zone, without and with the safety filter",
        description=(
            "Run SSP/NeedlePick-v0 with the default cylinder no-go zone, driven by the scripted "
            "expert (which ignores the zone): once bare and once under SafetyFilterWrapper with "
            "the shipped model. Prints success, collisions and the smallest tool margin of each, "
            "and writes a PNG: the scene under the filter and both tip trajectories."
        ),
    )
    demo.add_argument("--out", type=Path, default=Path("ssp_demo.png"), help="PNG path to write")
    add_seed(demo, help="episode seed")
    demo.add_argument("--env", default="SSP/NeedlePick-v0", help="task id")
    demo.add_argument("--nogo", default="cylinder", help="'sphere' or 'cylinder'")
    demo.add_argument("--video", type=Path, default=None,
                      help="also write a video (.gif, or .mp4 with the [video] extra): both "
                      "episodes side by side with the zone, the reference path, the safe margin "
                      "and a top-down map")
    demo.add_argument("--frame-every", type=positive_int, default=1,
                      help="video: one frame every N control steps (default 1; 2 halves a GIF)")
    add_overwrite(demo, "replace an existing --out picture or --video")
    demo.set_defaults(func=demo_command)


def _run(env: Any, seed: int, snapshot_step: int) -> dict[str, Any]:
    obs, _ = env.reset(seed=seed)
    tips = [obs["observation"][:3].copy()]
    frame = None
    collisions = 0
    margin = np.inf
    interventions = 0
    info: dict[str, Any] = {}
    for step in range(1, 10_000):
        obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
        tips.append(obs["observation"][:3].copy())
        collisions += int(info["collision"])
        margin = min(margin, info["tool_margin"])
        interventions += int(info.get("safety", {}).get("intervened", False))
        if step == snapshot_step:
            frame = env.render()
        if terminated or truncated:
            break
    return {
        "success": bool(info["is_success"]),
        "collisions": collisions,
        "steps": step,
        "margin": margin,
        "interventions": interventions,
        "tips": np.array(tips),
        "frame": frame,
        "zones": list(env.unwrapped.zones),
        "goal": np.asarray(obs["desired_goal"][:3]),
    }


def _zone_surface(ax: Any, zone: Any) -> None:
    from ssp_gym.envs.zones import CylinderZone  # (start-up time)

    u = np.linspace(0, 2 * np.pi, 30)
    if isinstance(zone, CylinderZone):
        a = zone.axis
        e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        h = np.linspace(-zone.length / 2, zone.length / 2, 8)
        uu, hh = np.meshgrid(u, h)
        pts = (zone.center[:, None, None] + zone.radius * (np.cos(uu) * e1[:, None, None]
               + np.sin(uu) * e2[:, None, None]) + hh * a[:, None, None])
    else:
        v = np.linspace(0, np.pi, 15)
        uu, vv = np.meshgrid(u, v)
        dirs = np.stack([np.cos(uu) * np.sin(vv), np.sin(uu) * np.sin(vv), np.cos(vv)])
        pts = zone.center[:, None, None] + zone.radius * dirs
    ax.plot_surface(*(1e3 * pts), color="red", alpha=0.25, linewidth=0)


def _picture(bare: dict[str, Any], safe: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib  # (start-up time)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (start-up time, as above)

    fig = plt.figure(figsize=(10, 4.2))
    ax0 = fig.add_subplot(1, 2, 1)
    ax0.imshow(safe["frame"])
    ax0.set_axis_off()
    ax0.set_title("under the safety filter")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    for zone in safe["zones"]:
        _zone_surface(ax, zone)
    for run, colour, name in ((bare, "tab:orange", "bare expert"),
                              (safe, "tab:blue", "expert + SafetyFilterWrapper")):
        t = 1e3 * run["tips"]
        label = f"{name}: {run['collisions']} colliding steps"
        ax.plot(t[:, 0], t[:, 1], t[:, 2], color=colour, label=label)
    ax.scatter(*(1e3 * safe["goal"]), color="green", s=30, label="goal")
    pts = 1e3 * np.concatenate([bare["tips"], safe["tips"], safe["goal"][None]])
    span = np.maximum(np.ptp(pts, axis=0), 1.0)
    ax.set_box_aspect(tuple(span))  # equal scale on the three axes
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(loc="upper left", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_write(path) as tmp:  # (its suffix: matplotlib picks the format by it)
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def demo_command(args: argparse.Namespace) -> int:
    """Handler of ``ssp-gym demo``."""
    # the outputs are checked before any episode runs
    check_output_file(args.out, overwrite=args.overwrite, flag="--out")
    if args.video is not None:
        from ssp_gym.cli.video import VIDEO_SUFFIXES  # (start-up time)

        if args.video.suffix.lower() not in VIDEO_SUFFIXES:
            raise ValueError(f"--video must end in .gif or .mp4, got {args.video}")
        check_output_file(args.video, overwrite=args.overwrite, flag="--video")
    from ssp_gym.wrappers import SafetyFilterWrapper  # (start-up time: the safety layer)

    results = {}
    for name in ("bare", "safe"):
        env = gym.make(args.env, nogo=args.nogo, render_mode="rgb_array")
        if name == "safe":
            env = SafetyFilterWrapper(env)
        try:
            results[name] = _run(env, args.seed, snapshot_step=25)
        finally:
            env.close()
    print(f"{args.env}, nogo={args.nogo!r}, seed {args.seed}, scripted expert "
          "(it ignores the zone)")
    print(f"  zone: {results['safe']['zones'][0]!r}")
    for name, label in (("bare", "without the safety layer"), ("safe", "with SafetyFilterWrapper")):
        r = results[name]
        extra = f", filter intervened on {r['interventions']} steps" if name == "safe" else ""
        print(f"  {label:26s} success={r['success']}  colliding steps={r['collisions']:3d} of "
              f"{r['steps']}  min tool margin={1e3 * r['margin']:+.2f} mm{extra}")
    _picture(results["bare"], results["safe"], args.out,
             f"{args.env} with a {args.nogo} no-go zone (seed {args.seed})")
    print(f"  picture: {args.out}")
    if args.video is not None:
        path = _video(args, SafetyFilterWrapper)
        print(f"  video: {path} ({path.stat().st_size // 1024} KiB)")
    return 0


def _video(args: argparse.Namespace, wrapper: Any) -> Path:
    """Record both episodes with frames and write the side-by-side video."""
    from ssp_gym.cli.video import compose_frames, record_episode, write_video  # (start-up time)

    runs = {}
    for name in ("bare", "safe"):
        env = gym.make(args.env, nogo=args.nogo, render_mode="rgb_array",
                       render_width=VIDEO_WIDTH, render_height=VIDEO_HEIGHT)
        if name == "safe":
            env = wrapper(env)
        try:
            runs[name] = record_episode(env, args.seed, frame_every=args.frame_every)
        finally:
            env.close()
    title = (f"{args.env}, {args.nogo} zone, seed {args.seed}: scripted expert (ignores the "
             "zone), bare vs SafetyFilterWrapper")
    frames = compose_frames(runs["bare"], runs["safe"], title)
    with atomic_write(args.video) as tmp:
        write_video(frames, tmp, fps=10.0 / args.frame_every)
    return args.video
