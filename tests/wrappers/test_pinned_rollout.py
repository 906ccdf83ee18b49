"""Seeded filtered rollouts pinned to the actions the filter applied: a faster step must not
change what the filter does. The pins were taken at commit 1a8b28c (before the per-step hot path
was trimmed) and retaken when the shipped models' bounds were recalibrated (they set the robust
terms): ``python tests/wrappers/test_pinned_rollout.py`` rewrites them with the code and models
of the checkout, so run it only after a change that is meant to alter the filtered actions.

``data/pinned_rollouts.json`` holds, per rollout, the applied actions, statuses and QP statuses
of 40 steps (the scripted expert on NeedleReach with the default cylinder; full speed at the
centre of GauzeRetrieve's default cylinder; full speed at the seam of two overlapping spheres
on NeedlePick, the second added with ``set_nogo`` after the reset).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.wrappers import SafetyFilterWrapper

PINNED = json.loads((Path(__file__).parent / "data" / "pinned_rollouts.json").read_text())


def _centre_action(centre: np.ndarray, obs: dict) -> np.ndarray:
    d = centre - obs["observation"][:3]
    return np.r_[d / np.abs(d).max(), 0.0, 0.0]


def _action(env: gym.Env, obs: dict, agent: str) -> np.ndarray:
    if agent == "expert":
        return env.unwrapped.oracle_action(obs)
    zones = env.unwrapped.zone_specs()
    centre = np.asarray(zones[0]["center"])
    if agent == "overlap":
        centre = 0.5 * (centre + np.asarray(zones[1]["center"]))
    return _centre_action(centre, obs)


#: Checkpoint entries that do not change what the filter does (file bookkeeping and notes).
_NOT_MODEL = ("format_version", "identity", "checksum", "info")


def _model_digests() -> dict[str, str]:
    """sha256 (first 16 hex digits) of what the filter uses of the shipped position-only model
    of each pinned task: its tensors and every metadata entry but the file's bookkeeping
    (``_NOT_MODEL``), as :func:`ssp_gym.file_identity.content_digest` hashes them. (The digest
    of the file's bytes, used before, also changed when a file was rewritten in a new format
    with the same model.)"""
    import torch

    from ssp_gym.dynamics.pretrained_models import pretrained_path
    from ssp_gym.file_identity import content_digest

    tasks = sorted({r["task"] for r in PINNED["rollouts"]})
    digests = {}
    for task in tasks:
        payload = torch.load(pretrained_path(task, True), map_location="cpu", weights_only=True)
        meta = json.loads(payload["metadata_json"])
        model = {k: v for k, v in meta.items() if k not in _NOT_MODEL}
        digests[task] = content_digest(model, payload["tensors"])[:16]
    return digests


def test_pins_were_taken_with_the_shipped_models() -> None:
    assert PINNED.get("models") == _model_digests(), (
        "the shipped dynamics models changed since the pins were taken: if the change is meant "
        "to alter the filtered actions, retake them (python tests/wrappers/test_pinned_rollout.py)")


def _record(rollout: dict) -> tuple[list, list, list]:
    """The applied actions, statuses and QP statuses of one pinned rollout's setting."""
    env = SafetyFilterWrapper(gym.make(rollout["task"], nogo=rollout["shape"]))
    obs, _ = env.reset(seed=rollout["seed"])
    if rollout["agent"] == "overlap":  # a second sphere 0.8 radii to the side
        z0 = env.unwrapped.zone_specs()[0]
        z1 = dict(z0, center=(np.asarray(z0["center"]) + [0.0, 0.8 * z0["radius"], 0.0]).tolist())
        env.unwrapped.set_nogo([z0, z1])
    actions, status, qp_status = [], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(PINNED["steps"]):
            obs, *_, info = env.step(_action(env, obs, rollout["agent"]))
            actions.append(info["safety"]["action"])
            status.append(info["safety"]["status"])
            qp_status.append(info["safety"]["qp_status"])
    env.close()
    return actions, status, qp_status


@pytest.mark.slow
@pytest.mark.parametrize("rollout", PINNED["rollouts"], ids=lambda r: f"{r['task']}-{r['agent']}")
def test_filtered_rollout_matches_the_pinned_actions(rollout: dict) -> None:
    actions, status, qp_status = _record(rollout)
    np.testing.assert_allclose(np.array(actions), np.array(rollout["actions"]), rtol=0, atol=1e-12)
    assert status == rollout["status"]
    assert qp_status == rollout["qp_status"]


if __name__ == "__main__":  # retake the pins (see the module doc)
    path = Path(__file__).parent / "data" / "pinned_rollouts.json"
    for r in PINNED["rollouts"]:
        acts, r["status"], r["qp_status"] = _record(r)
        r["actions"] = [np.asarray(a, dtype=float).tolist() for a in acts]
    PINNED["models"] = _model_digests()
    path.write_text(json.dumps(PINNED) + "\n")
    print(f"wrote {path}")
