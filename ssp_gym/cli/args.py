"""Argument types and shared flags of every ``ssp-gym`` subcommand (one copy each).

The command modules of :mod:`ssp_gym.cli` build their parsers from these, so a bad value is
reported the same way everywhere: argparse turns an :class:`argparse.ArgumentTypeError` into the
one-line ``ssp-gym <cmd>: error: argument --x: ...`` (see :mod:`ssp_gym.cli`). The flags that
several commands share (``--overwrite``, ``--device``, ``--seed``, ``--no-progress``) are added
by the ``add_*`` functions here, each command giving only the help that says what the flag
does there.

Standard library only at import (``--device`` checks its value with :mod:`ssp_gym.devices`
when it is parsed), so that building the parser stays cheap.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

__all__ = [
    "DEVICE_HELP",
    "action_index_or_none",
    "add_device",
    "add_no_progress",
    "add_overwrite",
    "add_seed",
    "device_arg",
    "finite_float",
    "fraction",
    "gpu_share",
    "int_list",
    "layer_widths",
    "name_spec",
    "nogo_arg",
    "non_negative_float",
    "non_negative_int",
    "positive_float",
    "positive_float_or_none",
    "positive_int",
    "positive_widths",
]


# ------------------------------------------------------------------------------ integers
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


def action_index_or_none(text: str) -> int | str:
    """An action index ``>= 0``, or the string ``"none"`` (``--gripper-entry``; ``None`` would
    read as "not given", so the command turns ``"none"`` into ``None`` itself)."""
    if text.strip().lower() == "none":
        return "none"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an action index >= 0 or 'none', got "
                                         f"{text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an action index >= 0 or 'none', got {value}")
    return value


# -------------------------------------------------------------------------------- numbers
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


def positive_float_or_none(text: str) -> float | str:
    """A finite number ``> 0``, or the string ``"none"`` (``--departure-threshold``; turned
    into ``None`` by the command, as :func:`action_index_or_none`)."""
    if text.strip().lower() == "none":
        return "none"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got "
                                         f"{text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got {value}")
    return value


def gpu_share(text: str) -> float:
    """GPUs per unit (``--gpus-per-unit``): a number ``>= 0``, a fraction only below 1 (Ray's
    rule: 0.25 and 2 are resources, 1.5 is not)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 and (value <= 1 or value.is_integer())):
        raise argparse.ArgumentTypeError(
            f"must be >= 0, a fraction only below 1 (0.5, 1, 2; not 1.5), got {text}")
    return value


# ---------------------------------------------------------------------------------- lists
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


# -------------------------------------------------------------------------- named values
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


def name_spec(text: str) -> tuple[str, str]:
    """``NAME=SPEC`` -> ``(NAME, SPEC)``, both stripped and non-empty (``benchmark --policy``;
    the spec itself is checked by the command)."""
    name, sep, spec = text.partition("=")
    if not sep or not name.strip() or not spec.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=SPEC (e.g. mine=runs/mine/model.zip), "
                                         f"got {text!r}")
    return name.strip(), spec.strip()


#: The ``--device`` help shared by the training commands.
DEVICE_HELP = ("where the networks train: auto (default: CUDA if available, else MPS, else the "
               "CPU), cpu, cuda, cuda:N or mps; the safety filter always runs on the CPU")


def device_arg(text: str) -> str:
    """``--device``: ``auto``, ``cpu``, ``cuda``, ``cuda:N`` or ``mps`` (checked for its form;
    whether the device is present is checked when the training starts)."""
    # (here, not at the top: start-up time; imported when a --device is parsed: ssp_gym.devices
    # brings ssp_gym.validation and numpy, which building the parser for --help does not need)
    from ssp_gym.devices import check_device_spec

    try:
        return check_device_spec("device", text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("device must be ")) from None


# --------------------------------------------------------------------------- shared flags
def add_overwrite(parser: Any, help: str) -> None:
    """``--overwrite`` (store true): replace an output the command would otherwise refuse
    (:mod:`ssp_gym.outputs`); ``help`` says which."""
    parser.add_argument("--overwrite", action="store_true", help=help)


def add_no_progress(parser: Any, help: str = "no progress bar") -> None:
    """``--no-progress`` (store true): no progress bar."""
    parser.add_argument("--no-progress", action="store_true", help=help)


def add_device(parser: Any, *, default: str | None = "auto", help: str = DEVICE_HELP) -> None:
    """``--device`` (:func:`device_arg`); ``default=None`` leaves it to a profile."""
    parser.add_argument("--device", type=device_arg, default=default, help=help)


def add_seed(parser: Any, default: int = 0, help: str | None = None) -> None:
    """``--seed`` (any integer)."""
    parser.add_argument("--seed", type=int, default=default, help=help)
