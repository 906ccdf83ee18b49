"""The benchmark grid (``ssp-gym benchmark``): tasks x zone shapes x policies x (bare / SSP
safety layer) x seeds x rollouts, its profiles (:mod:`~ssp_gym.benchmark.grid.config`), the
runner that trains and evaluates the cells (:mod:`~ssp_gym.benchmark.grid.runner`) and the
report (:mod:`~ssp_gym.benchmark.grid.report`). The entry points are re-exported by
:mod:`ssp_gym.benchmark`.
"""
