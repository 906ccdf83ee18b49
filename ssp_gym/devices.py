"""Where the learners compute: one helper that turns a device spec into a ``torch.device``, and
the one place that sets ``torch.backends`` for training.

Every learner (DEX, the SB3 baselines, behaviour cloning, the diffusion policy, the Neural ODE)
takes ``device=``: ``"auto"`` (default: CUDA if available, else Apple's MPS, else the CPU), or an
explicit ``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"mps"`` or a :class:`torch.device` of those
types. :func:`resolve_device` checks it and says what is missing when the device is not there.
The safety filter is not a learner: it evaluates the dynamics in numpy on the CPU
(:class:`~ssp_gym.dynamics.fast.FastControlAffine`, numba kernels, proxsuite) whatever device
trained the model, and every file is written from CPU tensors and read with
``map_location="cpu"``, so a file made on a GPU loads on a machine without one.

**Reproducibility.** What a fixed ``seed`` reproduces depends on the device:

- *CPU*: bitwise. The same seed, settings, torch build and thread count (the project trains with
  one torch thread) give the same policy file byte for byte, on this machine type; ``"auto"`` on
  a machine without a GPU is exactly ``"cpu"``.
- *GPU*: statistically. The seed fixes the same things as on the CPU: the initial weights (the
  networks are initialised on the CPU, then moved), the data order and the diffusion noise
  (drawn from CPU generators, then moved), DEX's exploration noise (numpy). But cuBLAS and cuDNN
  sum in other orders than the CPU (and differ between GPU models and library versions, some
  kernels from run to run), so the weights drift apart in the last bits and the drift grows
  over training. A GPU run gives another sample of the same training, with success rates
  within the spread over seeds, not the CPU's file.

**Backends** (:func:`configure_backends`, called by :func:`ssp_gym.policies.train_policy`, so
``ssp-gym train``, the benchmark and ``make-pretrained`` all use it): TF32 is off for CUDA
matrix products and cuDNN convolutions by default (PyTorch itself enables it for cuDNN
convolutions, which would round the diffusion U-Net's inputs to 10 mantissa bits on Ampere and
later GPUs); ``tf32=True`` (``--tf32``) turns both on for speed. cuDNN's autotuner
(``cudnn.benchmark``) stays off: it picks kernels by timing them, so the numbers of a run could
depend on what else the GPU was doing. The Neural ODE computes in float64, which TF32 never
touches; MPS has no float64, so the Neural ODE trains on CUDA or the CPU
(:func:`resolve_device` with ``float64=True``). None of these settings changes a CPU result.

>>> resolve_device("cpu")
device(type='cpu')
>>> check_device_spec("device", "gpu")
Traceback (most recent call last):
...
ValueError: device must be 'auto', 'cpu', 'cuda', 'cuda:N' or 'mps' (a torch device), got 'gpu'
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

from ssp_gym.validation import check_bool

if TYPE_CHECKING:
    import torch

__all__ = ["AUTO", "DEVICE_TYPES", "DeviceSpec", "check_device_spec", "configure_backends",
           "describe_device", "resolve_device"]

#: The spec that picks the best device present (CUDA, then MPS, then the CPU).
AUTO = "auto"
#: The torch device types a learner can train on.
DEVICE_TYPES: tuple[str, ...] = ("cpu", "cuda", "mps")
#: What ``device=`` accepts: ``"auto"``, a device string or a :class:`torch.device`.
DeviceSpec = Any

_SPEC = re.compile(r"^(cpu|cuda|mps)(?::(\d+))?$")
_WHAT = "'auto', 'cpu', 'cuda', 'cuda:N' or 'mps' (a torch device)"


def check_device_spec(name: str, spec: DeviceSpec) -> str:
    """The canonical string of a device spec (``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:1"``,
    ``"mps"``), checked for its form only: whether the device is present is
    :func:`resolve_device`'s question (a benchmark profile naming ``"cuda"`` is valid on a
    driver without a GPU whose Ray cluster has some).

    Raises:
        TypeError: ``spec`` is neither a string nor a :class:`torch.device`.
        ValueError: an unknown device type or a malformed index.
    """
    if not isinstance(spec, str):
        # (here, not at the top: start-up time, torch, tqdm load on first use)
        import torch

        if not isinstance(spec, torch.device):
            raise TypeError(f"{name} must be a string or a torch.device ({_WHAT}), got "
                            f"{spec!r} ({type(spec).__name__})")
        spec = str(spec)
    text = spec.strip().lower()
    if text == AUTO:
        return AUTO
    match = _SPEC.match(text)
    if match is None:
        raise ValueError(f"{name} must be {_WHAT}, got {spec!r}")
    kind, index = match.groups()
    if kind == "cpu" and index not in (None, "0"):
        raise ValueError(f"{name}: the CPU device has no index {index} (use 'cpu'), got {spec!r}")
    return text


def resolve_device(spec: DeviceSpec = AUTO, *, float64: bool = False) -> torch.device:
    """The :class:`torch.device` a learner computes on.

    Args:
        spec: ``"auto"`` (CUDA if ``torch.cuda.is_available()``, else MPS if available, else
            the CPU), ``"cpu"``, ``"cuda"`` (the current CUDA device), ``"cuda:N"``, ``"mps"``,
            or a :class:`torch.device` of those types.
        float64: the learner computes in float64 (the Neural ODE): ``"auto"`` skips MPS, and an
            explicit MPS device is refused (MPS has no float64).

    Raises:
        TypeError, ValueError: a malformed spec (:func:`check_device_spec`), or a device that
            this machine or this torch build does not have (the message says which and what
            to pass instead).
    """
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    import torch

    text = check_device_spec("device", spec)
    if text == AUTO:
        if torch.cuda.is_available():
            return torch.device("cuda")
        if not float64 and _mps_available():
            return torch.device("mps")
        return torch.device("cpu")
    device = torch.device(text)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = ("this torch build has no CUDA support" if torch.version.cuda is None
                   else "no CUDA device is visible (check the driver and CUDA_VISIBLE_DEVICES)")
            raise ValueError(f"device {text!r} is not available: {why} (torch "
                             f"{torch.__version__}); pass device='auto' or 'cpu'")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(f"device {text!r} does not exist: {count} CUDA device(s) are "
                             f"visible (cuda:0 to cuda:{count - 1})")
    elif device.type == "mps":
        if float64:
            raise ValueError(f"device {text!r}: this learner computes in float64, which MPS "
                             "does not support; pass device='cpu' or 'cuda'")
        if not _mps_available():
            raise ValueError(f"device {text!r} is not available: MPS (Apple GPUs) is not "
                             "available here; pass device='auto' or 'cpu'")
    return device


def _mps_available() -> bool:
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    import torch

    mps = getattr(torch.backends, "mps", None)
    return bool(mps is not None and mps.is_available())


def configure_backends(tf32: bool = False) -> None:
    """Set the ``torch.backends`` flags of a training (see the module docstring): TF32 for
    CUDA matrix products and cuDNN convolutions on only with ``tf32``, cuDNN's autotuner off.

    The flags are process-wide (PyTorch has no other kind) and only act on CUDA: CPU results
    are the same either way. :func:`ssp_gym.policies.train_policy` calls this; a script that
    builds the learners itself calls it once before training to get the same numerics.
    """
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    import torch

    tf32 = check_bool("tf32", tf32)
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32
    torch.backends.cudnn.benchmark = False


def describe_device(device: DeviceSpec) -> str:
    """``"cpu"``, or the device with its GPU's name, e.g. ``"cuda:0 (NVIDIA H100 80GB HBM3)"``
    (what a benchmark unit records as the place it ran)."""
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        index = torch.cuda.current_device() if device.index is None else device.index
        return f"cuda:{index} ({torch.cuda.get_device_name(index)})"
    return str(device)
