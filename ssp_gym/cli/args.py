"""Argument types and output helpers shared by every ``ssp-gym`` subcommand.

The ``*/_cli.py`` modules and :mod:`ssp_gym.demo_cli` build their parsers from these, so a bad
value is reported the same way everywhere: argparse turns an :class:`argparse.ArgumentTypeError`
into the one-line ``ssp-gym <cmd>: error: argument --x: ...`` (see :mod:`ssp_gym.cli`).

JSON output (``--json``) is strict JSON: the non-finite floats Python's :mod:`json` would write
as ``Infinity`` / ``NaN`` are written as ``null`` (for example ``min_safe_margin`` is infinite
when an episode has no zone).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping
from typing import Any

__all__ = [
    "DEVICE_HELP",
    "device_arg",
    "finite_float",
    "fraction",
    "int_list",
    "non_negative_float",
    "positive_float",
    "layer_widths",
    "positive_widths",
    "json_dumps",
    "json_safe",
    "nogo_arg",
    "non_negative_int",
    "positive_int",
]


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def positive_int(text: str) -> int:
    """An integer ``>= 1`` (``--episodes``, ``--steps``, ...)."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer ``>= 0`` (periods where ``0`` disables something, ``--workers``, ...)."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def finite_float(text: str) -> float:
    """A finite number (``inf`` and ``nan`` are refused here, not deep inside a command)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number ``> 0`` (learning rates, periods, gains)."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number ``>= 0`` (noise levels, limits where 0 means none)."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def fraction(text: str) -> float:
    """A number in ``[0, 1]`` (fractions, probabilities)."""
    value = finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return value


def int_list(text: str) -> list[int]:
    """Comma-separated integers, e.g. ``0,1,2``."""
    try:
        return [int(x) for x in text.replace(" ", "").split(",") if x != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None


def positive_widths(text: str) -> tuple[int, ...]:
    """At least one positive integer, separated by commas (``16,32``: channels, widths)."""
    widths = tuple(int_list(text))
    if not widths or min(widths) < 1:
        raise argparse.ArgumentTypeError(
            f"must be positive integers separated by commas, got {text!r}")
    return widths


def layer_widths(text: str) -> tuple[int, ...]:
    """:func:`positive_widths`, or ``()`` for ``0`` / ``none`` (no layers)."""
    return () if text.strip().lower() in ("0", "none") else positive_widths(text)


#: The ``--device`` help shared by the training commands.
DEVICE_HELP = ("where the networks train: auto (default: CUDA if available, else MPS, else the "
               "CPU), cpu, cuda, cuda:N or mps; the safety filter always runs on the CPU")


def device_arg(text: str) -> str:
    """``--device``: ``auto``, ``cpu``, ``cuda``, ``cuda:N`` or ``mps`` (checked for its form;
    whether the device is present is checked when the training starts)."""
    from ssp_gym.devices import check_device_spec

    try:
        return check_device_spec("device", text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("device must be ")) from None


def nogo_arg(text: str | None) -> Any:
    """``--nogo`` values: ``none``, ``sphere``, ``cylinder`` or a JSON zone dict / list (the
    ``nogo=`` argument of the environments, see :mod:`ssp_gym.envs.zones`)."""
    if text is None or text.lower() == "none":
        return None
    if text.strip().startswith(("{", "[")):
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise argparse.ArgumentTypeError(f"invalid JSON {text!r}: {exc}") from None
    if text not in ("sphere", "cylinder"):
        raise argparse.ArgumentTypeError(
            f"must be none, sphere, cylinder or a JSON zone dict/list, got {text!r}"
        )
    return text


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float (``inf``, ``-inf``, ``nan``) replaced by ``None``,
    through dicts, lists and tuples; numpy scalars and arrays become Python numbers / lists."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):  # numpy
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_dumps(value: Any, **kwargs: Any) -> str:
    """Strict JSON of ``value`` (non-finite floats as ``null``, see :func:`json_safe`)."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)
