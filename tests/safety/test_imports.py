"""``ssp_gym.safety`` stays free of simulator and learning frameworks."""

from __future__ import annotations

import ast
from pathlib import Path

import ssp_gym.safety

FORBIDDEN = {"gymnasium", "gym", "pybullet", "torch"}


def test_safety_sources_import_no_frameworks():
    root = Path(ssp_gym.safety.__file__).parent
    for path in root.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            for name in names:
                assert name.split(".")[0] not in FORBIDDEN, (path.name, name)


def test_public_api_exported():
    for name in (
        "Sphere",
        "Cylinder",
        "Box",
        "Union",
        "TaskSpaceBarrier",
        "SafetyFilter",
        "BatchSafetyFilter",
        "CLFPathFollower",
        "Barrier",
        "HighOrderBarrier",
    ):
        assert hasattr(ssp_gym.safety, name)
