"""benchmarks/safe_exploration.py: its verdicts and --report (finished runs only)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "safe_exploration.py"


def _module():
    spec = importlib.util.spec_from_file_location("safe_exploration", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(training: str, success: float, collisions: int) -> dict:
    return {"task": "NeedleReach", "method": "SAC+HER", "training": training, "seed": 0,
            "collision_steps": collisions, "success": success}


def test_verdicts_compare_against_bare_training() -> None:
    verdicts = _module().verdicts
    bare = _row("bare", 1.0, 900)
    assert verdicts([bare, _row("under the filter", 0.96, 0)])[0].endswith("target met.")
    assert verdicts([bare, _row("under the filter", 0.90, 0)])[0].endswith("target not met.")
    assert verdicts([bare, _row("under the filter", 1.0, 1)])[0].endswith("target not met.")
    assert verdicts([_row("under the filter", 1.0, 0)]) == []  # no bare run to compare


def test_report_lists_finished_runs_and_the_missing(tmp_path: Path) -> None:
    run = tmp_path / "sac-NeedleReach-bare-s0"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({
        "algo": "sac", "env_id": "SSP/NeedleReach-v0", "nogo": "cylinder", "safety": False,
        "steps": 300, "seed": 0, "algo_kwargs": {"train_freq": 100, "gradient_steps": 40},
        "final_evaluation": {"success": 1.0, "collision_rate": 1.0,
                             "success_no_violation": 0.0},
        "train_collisions": {"collision_steps": 12, "collision_episodes": 3},
        "wall_seconds": 1.0}))
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--tasks", "NeedleReach", "--algos", "sac", "--steps",
         "300", "--out", str(tmp_path), "--report"], capture_output=True, text=True, check=True)
    assert "| NeedleReach | SAC+HER | bare | 0 | 300 | 12 | 3 of 3 | 1.00 | 1.00 | 0.00 |" in (
        done.stdout)
    assert "Not trained yet (1 of 2 runs): sac-NeedleReach-filtered-nominal-s0" in done.stdout
    saved = json.loads((tmp_path / "results.json").read_text())
    assert len(saved["rows"]) == 1 and saved["missing"] == ["sac-NeedleReach-filtered-nominal-s0"]


def test_results_section_embeds_the_report(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location(
        "write_results", SCRIPT.parent / "write_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    (tmp_path / "results.md").write_text("# Safe exploration: NeedleReach, default cylinder\n\n"
                                         "`cmd`\n\n| a |\n|---|\n| 1 |\n")
    section = "\n".join(module._safe_exploration_section(tmp_path))
    assert section.startswith("\n## Safe exploration\n\nSafe exploration: NeedleReach")
    assert "`cmd`" in section and "| 1 |" in section
