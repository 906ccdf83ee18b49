"""The tube-frame row pair of RESULTS.md: read from the run's cells, written from its numbers."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from ssp_gym.benchmark import BenchmarkConfig
from ssp_gym.benchmark.grid.tube_frames import (
    DEMOS,
    FRAMES,
    frame_variant,
    frames_section,
    frames_summary,
)


def _data() -> dict:
    """Two policies on one cell: the world frame at 100 demonstrations holds CLF short."""
    rows, cells = [], []
    for frame in FRAMES:
        for demos in DEMOS:
            for algo, method in (("clf", "SSP-CLF"), ("dp", "SSP-DP")):
                snv = 0.55 if (frame, demos, algo) == ("absolute", 100, "clf") else 1.0
                out = {"success": snv, "success_no_violation": snv, "collision": 0.0,
                       "relaxed": 0.01}
                rows.append({"frame": frame, "demos": demos, "algo": algo, "method": method,
                             "cells": 1, "episodes": 20, **out})
                cells.append({"frame": frame, "demos": demos, "zone": "cylinder",
                              "task": "NeedlePick", "algo": algo, "method": method,
                              "rollouts": 20, **out})
    return {"profile": "t", "tasks": ["NeedlePick"], "zones": ["cylinder"], "seeds": [0],
            "rollouts": 20, "radius": 2.0, "rows": rows, "cells": cells}


def test_section_has_the_row_pair_and_names_the_shortfall() -> None:
    text = "\n".join(frames_section(_data(), "python benchmarks/tube_frames.py --out X"))
    assert "`python benchmarks/tube_frames.py --out X`" in text
    assert "| Tube | Policy | 100 demonstrations | 1000 demonstrations |" in text
    ok = "1.00 / 1.00 / 0.00"
    assert f"| World frame (absolute) | SSP-CLF | 0.55 / 0.55 / 0.00 | {ok} |" in text
    assert f"| Task frame (transferred) | SSP-CLF | {ok} | {ok} |" in text
    assert "SSP-CLF NeedlePick cylinder 100 demonstrations 0.55 (task frame 1.00)" in text
    assert "cells with a collision: 0 of 8" in text
    assert "never worse than the world frame" in text


def test_variants_change_only_the_tube_and_missing_cells_are_refused(tmp_path: Path) -> None:
    base = BenchmarkConfig(tasks=["NeedleReach"], zones=["sphere"], policies=["clf"], seeds=[0],
                           safety=[True], constraints=["joint"], paths={"enabled": False})
    v = frame_variant(base, "absolute", 1000)
    assert v.task_space_settings["frame"] == "absolute" and v.task_space_settings["demos"] == 1000
    assert base.task_space == {} and v.tasks == base.tasks
    with pytest.raises(SystemExit, match="lacks 1 cells of frame=absolute demos=100"):
        frames_summary(base, tmp_path)


def test_write_results_puts_the_row_pair_into_an_existing_results_file(tmp_path: Path) -> None:
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "write_results.py"
    spec = importlib.util.spec_from_file_location("write_results", path)
    wr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wr)
    run = tmp_path / "run"
    run.mkdir()
    (run / "tube_frames.json").write_text(json.dumps(_data()))
    results = tmp_path / "RESULTS.md"
    results.write_text("# R\n\n## Spatial and behavioural constraints\n\nThe table.\n\n"
                       "## Table II\n\nMore.\n")
    for _ in range(2):  # a second time replaces the first
        wr._insert_tube_frames(results, run)
        text = results.read_text()
        assert text.count("### The tube's frame") == 1
        assert text.index("The table.") < text.index("### The tube's frame") < text.index(
            "## Table II")
        assert text.endswith("## Table II\n\nMore.\n")
