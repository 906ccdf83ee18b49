"""Checkpoints: exact round trip, refusal of damaged or foreign files, env compatibility."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from _toy_env import ToyReachEnv, register_toy

from ssp_gym.dynamics import CHECKPOINT_VERSION, ControlAffineODE, ErrorBounds
from ssp_gym.file_identity import with_checksum


@pytest.fixture
def model() -> ControlAffineODE:
    torch.manual_seed(0)
    m = ControlAffineODE(env_id="SSPTest/ToyReach-v0", obs_dim=10, action_dim=5, substeps=2)
    rng = np.random.default_rng(0)
    m.set_normalization(rng.normal(0, 0.1, (50, 6)), rng.normal(0, 0.02, (50, 6)))
    m.bounds = ErrorBounds(e_sdot=np.array([0.1, 0.2, 0.3, 0.01, 0.02, 0.03]) / 7,
                           e_s=np.arange(1, 7) / 3e3, E_sdot=0.123456789012345, E_s=0.01,
                           num_transitions=42)
    m.info = {"note": "test"}
    return m


def test_round_trip_is_exact(model, tmp_path):
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = ControlAffineODE.load(path)
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    assert loaded.metadata() == model.metadata()
    np.testing.assert_array_equal(loaded.bounds.e_sdot, model.bounds.e_sdot)
    np.testing.assert_array_equal(loaded.bounds.e_s, model.bounds.e_s)
    assert loaded.bounds.E_sdot == model.bounds.E_sdot
    s = torch.randn(5, 6, dtype=torch.float64)
    a = torch.randn(5, 4, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(loaded.step(s, a), model.step(s, a))
    f1, g1, df1, dg1 = loaded.numpy().fg_jacobian(s[0].numpy())
    f2, g2, df2, dg2 = model.numpy().fg_jacobian(s[0].numpy())
    np.testing.assert_array_equal(df1, df2)
    np.testing.assert_array_equal(dg1, dg2)


def test_checkpoint_loads_with_weights_only(model, tmp_path):
    path = tmp_path / "m.pt"
    model.save(path)
    payload = torch.load(path, weights_only=True)
    meta = json.loads(payload["metadata_json"])
    assert meta["format_version"] == CHECKPOINT_VERSION
    assert meta["env_id"] == "SSPTest/ToyReach-v0"
    assert meta["state_indices"] == [0, 1, 2, 3, 4, 5] and meta["control_dt"] == 0.1
    assert path.stat().st_size < 100_000


def test_corrupted_file_is_refused(model, tmp_path):
    path = tmp_path / "m.pt"
    model.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupted"):
        ControlAffineODE.load(path)
    path.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="corrupted"):
        ControlAffineODE.load(path)
    with pytest.raises(FileNotFoundError):
        ControlAffineODE.load(tmp_path / "missing.pt")


def _rewrite(path, edit):
    """Edit the payload and seal it again (a fresh checksum, as a crafted file would carry):
    the checks behind the checksum must refuse it."""
    payload = torch.load(path, weights_only=True)
    edit(payload)
    meta = json.loads(payload["metadata_json"])
    payload["metadata_json"] = json.dumps(with_checksum(meta, payload["tensors"]))
    torch.save(payload, path)


def test_other_format_version_is_refused(model, tmp_path):
    path = tmp_path / "m.pt"
    model.save(path)

    def bump(p):
        meta = json.loads(p["metadata_json"])
        meta["format_version"] = CHECKPOINT_VERSION + 1
        p["metadata_json"] = json.dumps(meta)

    _rewrite(path, bump)
    with pytest.raises(ValueError, match="format version"):
        ControlAffineODE.load(path)


def test_foreign_or_incomplete_checkpoints_are_refused(model, tmp_path):
    path = tmp_path / "m.pt"
    torch.save({"weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="not an ssp-gym dynamics checkpoint"):
        ControlAffineODE.load(path)

    model.save(path)
    _rewrite(path, lambda p: p["tensors"].pop("net.0.weight"))
    with pytest.raises(ValueError, match=r"missing \['net.0.weight'\]"):
        ControlAffineODE.load(path)

    model.save(path)

    def drop_key(p):
        meta = json.loads(p["metadata_json"])
        del meta["control_dt"]
        p["metadata_json"] = json.dumps(meta)

    _rewrite(path, drop_key)
    with pytest.raises(ValueError, match="lacks"):
        ControlAffineODE.load(path)

    model.save(path)

    def wrong_shape(p):
        p["tensors"]["net.2.bias"] = torch.zeros(7, dtype=torch.float64)

    _rewrite(path, wrong_shape)
    with pytest.raises(ValueError, match="shape"):
        ControlAffineODE.load(path)


def test_check_compatible(model):
    env_id = register_toy()
    env = gym.make(env_id)
    model.check_compatible(env)  # fits
    msg = "trained on 'SSP/NeedlePick-v0' but the env is 'SSPTest/ToyReach-v0'"
    with pytest.raises(ValueError, match=msg):
        ControlAffineODE(env_id="SSP/NeedlePick-v0").check_compatible(env)
    wide = ControlAffineODE(state_indices=range(12), angle_dims=())
    with pytest.raises(ValueError, match="only 10 entries"):
        wide.check_compatible(env)
    with pytest.raises(ValueError, match="action entries"):
        ControlAffineODE(action_indices=range(6)).check_compatible(env)
    other_width = ControlAffineODE(obs_dim=13)
    with pytest.raises(ValueError, match="13-D observation"):
        other_width.check_compatible(ToyReachEnv())
    env.close()
