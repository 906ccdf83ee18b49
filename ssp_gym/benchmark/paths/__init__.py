"""The paper's toy experiment: reference path following with the CLF, and the CLF + CBF filter.

Two parts, as in the paper's section "Experiment with Toy Examples":

(a) **Tracking table.** For each path (straight, circular, triangular) of ``SSP/PathFollow-v0``
    the CLF follower (:class:`ssp_gym.policies.CLFPolicy`, gain ``beta``) runs alone ("CLF
    only") and under :class:`ssp_gym.wrappers.SafetyFilterWrapper` (gain ``gamma``, the wrapper's
    default ``sampled_data="convex"``) with a no-go zone on the path ("CLF + CBF"). Per step:

    * *CLF phase* (the filter did not change the nominal action, ``info["safety"]["intervened"]``
      false): the deviation is ``info["tracking_deviation"]``, the tip's distance to the
      reference path;
    * *CBF phase* (the filter intervened): the deviation is measured relative to the zone
      boundary, ``info["safe_margin"]``, the tip's signed distance to the zone surface (smallest
      over the physics substeps of the step, negative inside);
    * *total*: the mean over all steps of whichever of the two applies.

    "CLF only" runs in the same env *with* the zone (zones are virtual: they do not change the
    motion), so its episodes are the same paths and zones as the "CLF + CBF" ones and its
    collision rate says how often the unfiltered policy enters the zone.

(b) **Gain ablations** on ``ablation_path``: the CLF gain ``beta`` (CLF only, average tracking
    deviation) and the CBF gain ``gamma`` (CLF + CBF, average safe margin = the mean CBF-phase
    deviation), each next to the paper's value (:data:`PAPER_BETA_DEVIATION_M`,
    :data:`PAPER_GAMMA_MARGIN_M`). The default ``"convex"`` sampled-data condition needs
    ``gamma * control_dt <= 1``, i.e. ``gamma <= 10`` at the env's 0.1 s control period; the
    continuous-time condition alone (``"none"``) accepts larger gains but then lets the tool into
    the zone between samples. So for *every* gamma the ablation enforces the discrete-time
    condition ``b(x_{k+1}) >= exp(-gamma dt) b(x_k)`` that the paper's continuous-time one
    implies over a held control period (``ablation_sampled_data="zoh"``,
    :func:`~ssp_gym.benchmark.paths.config.filter_gain`): the wrapper's default convex rows at
    the gain ``(1 - exp(-gamma dt)) / dt``. The collisions are counted per gamma at the physics
    substeps, as everywhere.

Statistics. Phase means are pooled over the steps of all episodes (an episode with more CBF
steps weighs more); the ``std`` next to them is the standard deviation of the per-episode means
(the error bars of the ablation figure). Rates are fractions of episodes. Episode ``i`` of every
condition uses the reset seed ``seed * 1000 + i`` (so ``episodes <= 1000``): the conditions see
the same paths and zones (paired comparisons).

The nominal under the filter is :class:`~ssp_gym.policies.detour_clf.DetourCLFPolicy` when
``detour=True`` (default): the plain follower waits for a waypoint the zone blocks and would
stall at the zone surface; the detour one aims past it and lets the filter's deadlock escape
carry the tool round.

The code lives in :mod:`~ssp_gym.benchmark.paths.config` (settings),
:mod:`~ssp_gym.benchmark.paths.runs` (episodes and metrics) and
:mod:`~ssp_gym.benchmark.paths.report` (outputs); this module is their public entry point.
:func:`run_path_experiment` writes into ``out``: ``paths.json`` (every number, per episode too,
and the trajectory of the figure), ``paths.md`` (:func:`render_markdown`),
``path_trajectory.png`` (:func:`plot_trajectory`) and ``ablation.png`` (:func:`plot_ablation`).

>>> cfg = PathExperimentConfig(paths=["straight"], episodes=2)  # doctest: +SKIP
>>> result = run_path_experiment(cfg, Path("results/paths"))  # doctest: +SKIP
"""

from __future__ import annotations

from ssp_gym.benchmark.paths.config import (
    ABLATION_SAMPLED_DATA_MODES,
    CONTROL_DT,
    ENV_ID,
    NOGO_SHAPES,
    SAMPLED_DATA_MODES,
    SEED_STRIDE,
    PathExperimentConfig,
    filter_gain,
)
from ssp_gym.benchmark.paths.report import (
    ABLATION_PNG,
    JSON_NAME,
    MARGIN_CLIP_MM,
    MD_NAME,
    PAPER_BETA,
    PAPER_BETA_DEVIATION_M,
    PAPER_GAMMA,
    PAPER_GAMMA_MARGIN_M,
    TRAJECTORY_PNG,
    load_result,
    plot_ablation,
    plot_trajectory,
    render_markdown,
    shade_runs,
    write_outputs,
)
from ssp_gym.benchmark.paths.runs import run_path_experiment
from ssp_gym.policies.detour_clf import (
    BLOCKED_CLEARANCE,
    DETOUR_REACH,
    NOMINAL_LOOKAHEAD,
    DetourCLFPolicy,
)

__all__ = [
    "ABLATION_PNG",
    "ABLATION_SAMPLED_DATA_MODES",
    "BLOCKED_CLEARANCE",
    "CONTROL_DT",
    "DETOUR_REACH",
    "ENV_ID",
    "JSON_NAME",
    "MARGIN_CLIP_MM",
    "MD_NAME",
    "NOGO_SHAPES",
    "NOMINAL_LOOKAHEAD",
    "PAPER_BETA",
    "PAPER_BETA_DEVIATION_M",
    "PAPER_GAMMA",
    "PAPER_GAMMA_MARGIN_M",
    "SAMPLED_DATA_MODES",
    "SEED_STRIDE",
    "TRAJECTORY_PNG",
    "DetourCLFPolicy",
    "PathExperimentConfig",
    "filter_gain",
    "load_result",
    "plot_ablation",
    "plot_trajectory",
    "render_markdown",
    "run_path_experiment",
    "shade_runs",
    "write_outputs",
]
