"""Side-by-side videos of an episode without and with the safety layer (``ssp-gym demo --video``).

Each video frame shows, left to right: the bare episode's camera view, the filtered episode's
camera view (both with the zone drawn translucent by the env, the tool's current safe margin
written over it and a red border on a colliding step), and a top-down map (x-y, millimetres)
with the zone's footprint, the task's reference path (``env.unwrapped.reference_path()``), the
goal and both tool-tip traces so far.

GIF files are written with Pillow (always installed); MP4 files with imageio and its ffmpeg
plugin, the ``[video]`` extra (``pip install "ssp-gym[video]"``), which also gives Gymnasium's
``RecordVideo`` what it needs.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["EpisodeFrames", "compose_frames", "record_episode", "write_video"]

#: Video formats by file suffix.
VIDEO_SUFFIXES = (".gif", ".mp4")
#: Colours (RGB) of the drawings.
BARE_RGB = (230, 120, 20)
SAFE_RGB = (30, 100, 220)
ZONE_RGB = (220, 40, 40)
PATH_RGB = (150, 150, 150)
GOAL_RGB = (20, 160, 60)
#: Height of the title strip above the panels, pixels.
TITLE_HEIGHT = 18
#: How much wider than the motion's extent the map is.
MAP_PADDING = 1.4
#: Heights (metres, in the tray frame) at which the zone footprint is sampled for the map.
FOOTPRINT_HEIGHTS = np.linspace(0.0, 0.07, 15)


@dataclass
class EpisodeFrames:
    """One recorded episode: a camera frame, tool tip and safe margin every recorded step."""

    frames: list[np.ndarray] = field(default_factory=list)
    tips: list[np.ndarray] = field(default_factory=list)
    margins: list[float] = field(default_factory=list)
    collided: list[bool] = field(default_factory=list)
    intervened: list[bool] = field(default_factory=list)
    zones: list[Any] = field(default_factory=list)
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    goal: np.ndarray = field(default_factory=lambda: np.zeros(3))
    collisions: int = 0
    success: bool = False


def record_episode(env: Any, seed: int, policy: Callable[[Any], np.ndarray] | None = None,
                   frame_every: int = 1) -> EpisodeFrames:
    """Run one episode of ``env`` (made with ``render_mode="rgb_array"``) and keep a frame every
    ``frame_every`` steps (and of the first and last step).

    Args:
        env: the env, bare or filtered.
        seed: reset seed.
        policy: ``obs -> action``; default the scripted expert ``env.unwrapped.oracle_action``.
        frame_every: record every this many steps.
    """
    if not isinstance(frame_every, int) or frame_every < 1:
        raise ValueError(f"frame_every must be an integer >= 1, got {frame_every!r}")
    act = policy if policy is not None else env.unwrapped.oracle_action
    obs, info = env.reset(seed=seed)
    rec = EpisodeFrames(zones=list(env.unwrapped.zones),
                        path=np.asarray(env.unwrapped.reference_path(), dtype=np.float64),
                        goal=np.asarray(obs["desired_goal"], dtype=np.float64)[:3].copy())

    def keep(info: dict[str, Any]) -> None:
        rec.frames.append(np.asarray(env.render()))
        rec.tips.append(np.asarray(obs["observation"][:3], dtype=np.float64).copy())
        rec.margins.append(float(info.get("safe_margin", np.inf)))
        rec.collided.append(bool(info.get("collision", False)))
        rec.intervened.append(bool(info.get("safety", {}).get("intervened", False)))

    keep(info)
    step = 0
    while True:
        obs, _, terminated, truncated, info = env.step(act(obs))
        step += 1
        rec.collisions += int(bool(info["collision"]))
        done = bool(terminated or truncated)
        if step % frame_every == 0 or done:
            keep(info)
        if done:
            rec.success = bool(info.get("is_success", False))
            return rec


def _font(size: int) -> Any:
    from PIL import ImageFont  # (here, not at the top: start-up time)

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def _footprint(zones: Sequence[Any], xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """``(len(ys), len(xs))`` bool: whether some height of the column at ``(x, y)`` is inside
    a zone (the zone seen from above)."""
    gx, gy = np.meshgrid(xs, ys)
    inside = np.zeros(gx.shape, dtype=bool)
    for zone in zones:
        for z in FOOTPRINT_HEIGHTS:
            pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
            inside |= (zone.signed_distance(pts) < 0).reshape(gx.shape)
    return inside


class _Map:
    """The top-down map panel: a fixed background (zone, path, goal) and the traces drawn on
    a copy per frame."""

    def __init__(self, bare: EpisodeFrames, safe: EpisodeFrames, size: int) -> None:
        from PIL import Image, ImageDraw  # (here, not at the top: start-up time)

        # the map frames the motion (traces, path, goal); a zone reaching further is clipped
        pts = np.concatenate([np.array(bare.tips), np.array(safe.tips), safe.path[:, :3],
                              safe.goal[None]])[:, :2]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) * MAP_PADDING + 2e-3
        self.lo, self.scale, self.size = centre - half, size / (2 * half), size
        image = Image.new("RGB", (size, size), (250, 250, 250))
        xs = self.lo[0] + (np.arange(size) + 0.5) / self.scale
        ys = self.lo[1] + (size - np.arange(size) - 0.5) / self.scale  # image rows go down
        mask = _footprint(safe.zones, xs, ys)
        pixels = np.asarray(image).copy()
        pixels[mask] = (0.45 * np.array(ZONE_RGB) + 0.55 * 250).astype(np.uint8)
        image = Image.fromarray(pixels)
        draw = ImageDraw.Draw(image)
        path = [self.pixel(p) for p in safe.path]
        if len(path) > 1:  # wide, so that it shows beside a trace that follows it
            draw.line(path, fill=PATH_RGB, width=5, joint="curve")
        gx, gy = self.pixel(safe.goal)
        draw.ellipse([gx - 3, gy - 3, gx + 3, gy + 3], outline=GOAL_RGB, width=2)
        draw.text((3, 2), "top view", fill=(60, 60, 60), font=_font(10))
        draw.text((3, size - 13), "zone", fill=ZONE_RGB, font=_font(10))
        draw.text((35, size - 13), "path", fill=PATH_RGB, font=_font(10))
        draw.text((66, size - 13), "goal", fill=GOAL_RGB, font=_font(10))
        self.background = image

    def pixel(self, point: np.ndarray) -> tuple[float, float]:
        x = (float(point[0]) - self.lo[0]) * self.scale
        y = self.size - (float(point[1]) - self.lo[1]) * self.scale
        return (x, y)

    def frame(self, bare: EpisodeFrames, safe: EpisodeFrames, k: int) -> Any:
        from PIL import ImageDraw  # (here, not at the top: start-up time)

        image = self.background.copy()
        draw = ImageDraw.Draw(image)
        for run, colour in ((bare, BARE_RGB), (safe, SAFE_RGB)):
            j = min(k, len(run.tips) - 1)
            trace = [self.pixel(p) for p in run.tips[: j + 1]]
            if len(trace) > 1:
                draw.line(trace, fill=colour, width=2)
            x, y = trace[-1]
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        return image


def _camera_panel(run: EpisodeFrames, k: int, label: str, colour: tuple[int, int, int]) -> Any:
    from PIL import Image, ImageDraw  # (here, not at the top: start-up time)

    j = min(k, len(run.frames) - 1)
    image = Image.fromarray(run.frames[j])
    draw = ImageDraw.Draw(image)
    margin = run.margins[j]
    text = "no zone" if not np.isfinite(margin) else f"safe margin {1e3 * margin:+.1f} mm"
    font = _font(12)
    draw.rectangle([0, 0, image.width, 32], fill=(255, 255, 255))
    draw.text((4, 2), label, fill=colour, font=font)
    draw.text((4, 17), text, fill=(200, 0, 0) if margin < 0 else (0, 120, 0), font=font)
    if run.intervened[j]:
        draw.text((image.width - 70, 17), "filter acts", fill=SAFE_RGB, font=font)
    if run.collided[j]:
        draw.rectangle([0, 0, image.width - 1, image.height - 1], outline=(230, 0, 0), width=4)
    return image


def compose_frames(bare: EpisodeFrames, safe: EpisodeFrames, title: str) -> list[np.ndarray]:
    """The video frames ``(H, W, 3)`` uint8 of the two episodes side by side (see the module
    docstring); the shorter episode holds its last frame."""
    from PIL import Image, ImageDraw  # (here, not at the top: start-up time)

    if not bare.frames or not safe.frames:
        raise ValueError("both episodes need recorded frames")
    h, w = safe.frames[0].shape[:2]
    world = _Map(bare, safe, h)
    n = max(len(bare.frames), len(safe.frames))
    out = []
    for k in range(n):
        canvas = Image.new("RGB", (2 * w + h, h + TITLE_HEIGHT), (255, 255, 255))
        ImageDraw.Draw(canvas).text((4, 3), title, fill=(0, 0, 0), font=_font(11))
        canvas.paste(_camera_panel(bare, k, f"bare: {bare.collisions} colliding steps",
                                   BARE_RGB), (0, TITLE_HEIGHT))
        canvas.paste(_camera_panel(safe, k, f"filtered: {safe.collisions} colliding steps",
                                   SAFE_RGB), (w, TITLE_HEIGHT))
        canvas.paste(world.frame(bare, safe, k), (2 * w, TITLE_HEIGHT))
        out.append(np.asarray(canvas))
    return out


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike[str],
                fps: float = 10.0) -> Path:
    """Write ``frames`` as a GIF (Pillow) or MP4 (imageio + ffmpeg, the ``[video]`` extra),
    chosen by the suffix of ``path``.

    Raises:
        ValueError: another suffix, no frames, a non-positive ``fps``, or MP4 without the
            ``[video]`` extra installed (checked before anything is written).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"video path must end in {' or '.join(VIDEO_SUFFIXES)}, got {path}")
    if not frames:
        raise ValueError("no frames to write")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if suffix == ".mp4":
        try:  # (here, not at the top: start-up time; imageio is optional, MP4 only)
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio writes MP4 with)
        except ImportError as exc:
            raise ValueError(
                f"writing {path.name} needs imageio and imageio-ffmpeg: pip install "
                "'ssp-gym[video]' (or write a .gif, which needs nothing more)"
            ) from exc
        path.parent.mkdir(parents=True, exist_ok=True)
        with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                                ffmpeg_log_level="error") as writer:
            for frame in frames:
                writer.append_data(np.asarray(frame, dtype=np.uint8))
        return path
    from PIL import Image  # (here, not at the top: start-up time)

    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    # one adaptive palette for the whole clip (from frames spread over it) keeps the file
    # small and the colours steady
    sample = np.concatenate([np.asarray(frames[i], dtype=np.uint8) for i in
                             np.linspace(0, len(frames) - 1, min(len(frames), 8)).astype(int)])
    palette = Image.fromarray(sample).quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    quantized = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    path.parent.mkdir(parents=True, exist_ok=True)
    quantized[0].save(path, save_all=True, append_images=quantized[1:],
                      duration=int(round(1000 / fps)), loop=0, optimize=True)
    return path
