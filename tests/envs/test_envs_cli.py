"""``ssp-gym demo`` (bare vs filtered expert) and ``ssp-gym dev render-docs``."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from ssp_gym.cli import main
from ssp_gym.cli.dev import DOC_IMAGES


def test_demo_prints_counts_and_writes_png(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "scene.png"
    assert main(["demo", "--out", str(out), "--seed", "0"]) == 0
    text = capsys.readouterr().out
    bare = next(line for line in text.splitlines() if "without the safety layer" in line)
    safe = next(line for line in text.splitlines() if "with SafetyFilterWrapper" in line)

    def colliding(line: str) -> int:
        return int(line.split("colliding steps=")[1].split()[0])

    assert colliding(bare) > 0  # the expert ignores the default cylinder
    assert colliding(safe) == 0 and "success=True" in safe
    with Image.open(out) as img:
        assert img.size[0] > 600 and img.size[1] > 300


def test_render_docs_writes_one_small_png_per_task(tmp_path: Path) -> None:
    assert main(["dev", "render-docs", "--out-dir", str(tmp_path)]) == 0
    for name in DOC_IMAGES.values():
        path = tmp_path / name
        assert path.stat().st_size < 50_000
        with Image.open(path) as img:
            assert img.size == (320, 240)


def test_nogo_argument_forms() -> None:
    import argparse

    from ssp_gym.cli.args import nogo_arg

    assert nogo_arg("none") is None and nogo_arg("sphere") == "sphere"
    assert nogo_arg('{"type": "sphere", "center": [0, 0, 0], "radius": 0.01}')["radius"] == 0.01
    for bad in ("cube", "{not json"):
        with pytest.raises(argparse.ArgumentTypeError):
            nogo_arg(bad)
