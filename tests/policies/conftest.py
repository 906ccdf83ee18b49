"""Shared fixtures: a few NeedleReach demonstrations in a temporary Minari root."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ssp_gym.policies import Demonstrations, demonstrations

# Small nets on a shared CPU: one thread is the fastest and fights nobody for cores.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Minari root private to the test session, holding :func:`reach_demos`' ten NeedleReach
    demonstrations from the start: a test that asks for fewer then reads those instead of
    collecting a smaller dataset that a later ``reach_demos`` could not use."""
    root = tmp_path_factory.mktemp("minari")
    demonstrations("SSP/NeedleReach-v0", 10, root=root)
    return root


@pytest.fixture(scope="session")
def reach_demos(demo_root: Path) -> Demonstrations:
    """Ten scripted-expert demonstrations of SSP/NeedleReach-v0."""
    return demonstrations("SSP/NeedleReach-v0", 10, root=demo_root)
