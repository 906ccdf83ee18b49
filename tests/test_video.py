"""``ssp-gym demo --video``: side-by-side frames, GIF / MP4 writing, refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ssp_gym.cli import main
from ssp_gym.cli.video import (
    SAFE_RGB,
    TITLE_HEIGHT,
    ZONE_RGB,
    EpisodeFrames,
    compose_frames,
    write_video,
)
from ssp_gym.envs.zones import SphereZone

H, W = 48, 64


def _episode(n: int, colour: int, collide_at: int | None = None) -> EpisodeFrames:
    tips = [np.array([0.01 * k / n, 0.0, 0.03]) for k in range(n)]
    return EpisodeFrames(
        frames=[np.full((H, W, 3), colour, dtype=np.uint8) for _ in range(n)],
        tips=tips, margins=[0.004 - 0.001 * k for k in range(n)],
        collided=[k == collide_at for k in range(n)], intervened=[False] * n,
        zones=[SphereZone(center=np.array([0.005, 0.0, 0.03]), radius=0.002)],
        path=np.array([[0.0, 0.0, 0.03], [0.01, 0.0, 0.03]]), goal=np.array([0.01, 0.0, 0.03]),
        collisions=int(collide_at is not None))


def test_compose_frames_lays_out_both_runs_and_the_map() -> None:
    bare, safe = _episode(6, 40, collide_at=5), _episode(4, 200)
    frames = compose_frames(bare, safe, "title")
    assert len(frames) == 6  # the shorter run holds its last frame
    assert frames[0].shape == (H + TITLE_HEIGHT, 2 * W + H, 3)
    last = frames[-1]
    # the colliding step of the bare run has a red border; the filtered one keeps its pixels
    assert tuple(last[H + TITLE_HEIGHT - 1, W // 2]) == (230, 0, 0)
    assert tuple(last[H + TITLE_HEIGHT - 2, W + W // 2]) == (200, 200, 200)
    map_panel = last[TITLE_HEIGHT:, 2 * W:].reshape(-1, 3).astype(int)
    zone_tint = (0.45 * np.array(ZONE_RGB) + 0.55 * 250).astype(int)
    assert (np.abs(map_panel - zone_tint).sum(axis=1) == 0).any()  # the zone's footprint
    assert (np.abs(map_panel - np.array(SAFE_RGB)).sum(axis=1) == 0).any()  # filtered trace


def test_write_gif_and_refusals(tmp_path: Path) -> None:
    from PIL import Image

    frames = [np.full((H, W, 3), 20 * k, dtype=np.uint8) for k in range(5)]
    path = write_video(frames, tmp_path / "v.gif", fps=5)
    with Image.open(path) as im:
        assert im.size == (W, H) and im.n_frames == 5
        assert im.info["duration"] == 200
    for bad, match in (("v.avi", "must end in .gif or .mp4"),):
        with pytest.raises(ValueError, match=match):
            write_video(frames, tmp_path / bad)
    with pytest.raises(ValueError, match="no frames"):
        write_video([], tmp_path / "e.gif")
    with pytest.raises(ValueError, match="fps must be positive"):
        write_video(frames, tmp_path / "f.gif", fps=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.gif"]


def test_write_mp4(tmp_path: Path) -> None:
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v2 as imageio

    frames = [np.full((H, W, 3), 20 * k, dtype=np.uint8) for k in range(7)]
    path = write_video(frames, tmp_path / "v.mp4", fps=10)
    reader = imageio.get_reader(path)
    assert reader.count_frames() == 7
    reader.close()


def test_demo_refuses_a_bad_video_path_before_running(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path / "d.png"), "--video",
                 str(tmp_path / "d.avi")]) == 2
    assert "--video must end in .gif or .mp4" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_demo_writes_the_side_by_side_gif(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    gif = tmp_path / "demo.gif"
    assert main(["demo", "--env", "SSP/NeedleReach-v0", "--nogo", "sphere", "--out",
                 str(tmp_path / "d.png"), "--video", str(gif), "--frame-every", "10"]) == 0
    assert f"video: {gif}" in capsys.readouterr().out
    with Image.open(gif) as im:
        assert im.size == (2 * 256 + 192, 192 + TITLE_HEIGHT) and im.n_frames >= 2


def test_record_video_works_with_the_video_extra(tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    import ssp_gym  # noqa: F401  (registers the envs)

    base = gym.make("SSP/NeedleReach-v0", render_mode="rgb_array", render_width=64,
                    render_height=48)
    env = RecordVideo(base, str(tmp_path / "videos"), episode_trigger=lambda _: True,
                      disable_logger=True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    env.close()
    assert [p.suffix for p in (tmp_path / "videos").iterdir()] == [".mp4"]
