"""The paper's experiments as one command (``ssp-gym benchmark``): the grid of tasks x zone
shapes x policies x (bare / SSP safety layer) x seeds x rollouts with the paper's metrics, the
path-following experiment and the gain ablations, tables and figures.

>>> from ssp_gym.benchmark import load_config
>>> cfg = load_config("quick")  # ssp_gym/benchmark/profiles/quick.toml
>>> cfg.safety
[False, True]

:func:`run_benchmark` runs a profile (resumable, local processes or Ray);
:func:`evaluate_agents` evaluates agents you hold in Python as the same rows (your own agent in
a profile: ``[custom_policies]``, :mod:`ssp_gym.benchmark.grid.agents`);
:mod:`ssp_gym.benchmark.grid.report` holds the tables and figures.
"""

from __future__ import annotations

from ssp_gym.benchmark.grid.config import ALL_TASKS, BENCH_POLICIES, BenchmarkConfig, load_config
from ssp_gym.benchmark.grid.evaluate import evaluate_agents
from ssp_gym.benchmark.grid.runner import BenchmarkRun, benchmark_status, cell_specs, run_benchmark

__all__ = [
    "ALL_TASKS",
    "BENCH_POLICIES",
    "BenchmarkConfig",
    "BenchmarkRun",
    "benchmark_status",
    "cell_specs",
    "evaluate_agents",
    "load_config",
    "run_benchmark",
]
