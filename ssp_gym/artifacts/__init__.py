"""Making the shipped artefacts: the pretrained dynamics models and the pretrained policies.

This package sits above everything it builds from (``envs``, ``data``, ``dynamics``,
``wrappers``, ``policies``, ``benchmark``) and below the command line: making a model's
calibration sources rolls out learned policies under the filter, and making a policy's summary
evaluates it under the filter, so neither can live in the package whose artefact it makes
without an import against the layers (``pyproject.toml``'s import-linter contract).

* :mod:`ssp_gym.artifacts.dynamics`: ``ssp-gym make-pretrained dynamics`` (collect, train,
  calibrate and check the shipped position and full-pose models).
* :mod:`ssp_gym.artifacts.policies`: ``ssp-gym make-pretrained policies`` (train, evaluate and
  ship the DP and DEX policies, their ``summary.json``).
"""
