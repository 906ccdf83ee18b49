"""ssp_gym.devices: device specs, their resolution (with the machine's devices faked where the
test needs a GPU it does not have), and the backend flags of a training."""

from __future__ import annotations

import pytest
import torch

from ssp_gym.devices import (
    check_device_spec,
    configure_backends,
    describe_device,
    resolve_device,
)


@pytest.fixture
def backend_flags():
    """Restore the process-wide torch.backends flags a test changes."""
    saved = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32,
             torch.backends.cudnn.benchmark)
    yield
    (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32,
     torch.backends.cudnn.benchmark) = saved


def _machine(monkeypatch, cuda: int = 0, mps: bool = False) -> None:
    """Pretend this machine has ``cuda`` CUDA devices and MPS or not (only the queries the
    resolver makes; nothing is allocated on the pretended devices)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: cuda)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: mps)


def test_spec_forms() -> None:
    assert check_device_spec("device", "auto") == "auto"
    assert check_device_spec("device", " CUDA:1 ") == "cuda:1"
    assert check_device_spec("device", "mps") == "mps"
    assert check_device_spec("device", "cpu:0") == "cpu:0"
    assert check_device_spec("device", torch.device("cuda", 2)) == "cuda:2"
    for bad in ("gpu", "cuda:x", "cuda:", "meta", "xla", "", "cpu:1", "auto:0"):
        with pytest.raises(ValueError, match="device"):
            check_device_spec("device", bad)
    with pytest.raises(TypeError, match="string or a torch.device"):
        check_device_spec("device", 0)
    with pytest.raises(ValueError, match="must be 'auto', 'cpu', 'cuda', 'cuda:N' or 'mps'"):
        check_device_spec("device", "gpu")


def test_auto_picks_cuda_then_mps_then_cpu(monkeypatch) -> None:
    _machine(monkeypatch, cuda=0, mps=False)
    assert resolve_device("auto") == torch.device("cpu")
    _machine(monkeypatch, cuda=0, mps=True)
    assert resolve_device("auto") == torch.device("mps")
    assert resolve_device("auto", float64=True) == torch.device("cpu")  # MPS has no float64
    _machine(monkeypatch, cuda=2, mps=True)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device("auto", float64=True) == torch.device("cuda")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)


def test_absent_devices_are_refused_with_what_to_do(monkeypatch) -> None:
    _machine(monkeypatch, cuda=0, mps=False)
    with pytest.raises(ValueError, match="'cuda' is not available.*device='auto' or 'cpu'"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="MPS .* not available"):
        resolve_device("mps")
    _machine(monkeypatch, cuda=1, mps=True)
    with pytest.raises(ValueError, match=r"'cuda:3' does not exist: 1 CUDA device\(s\)"):
        resolve_device("cuda:3")
    with pytest.raises(ValueError, match="float64, which MPS does not support"):
        resolve_device("mps", float64=True)
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_on_this_machine_names_the_reason() -> None:
    with pytest.raises(ValueError, match="not available: (this torch build has no CUDA|no CUDA "
                                         "device is visible)"):
        resolve_device("cuda")


def test_backend_flags(backend_flags) -> None:
    torch.backends.cudnn.benchmark = True
    configure_backends(tf32=True)
    assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    assert not torch.backends.cudnn.benchmark
    configure_backends()
    assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.allow_tf32
    with pytest.raises(TypeError, match="tf32 must be a bool"):
        configure_backends(tf32="yes")  # type: ignore[arg-type]


def test_describe_cpu() -> None:
    assert describe_device("cpu") == "cpu"
    assert describe_device(torch.device("cpu")) == "cpu"
