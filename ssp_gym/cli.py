"""The ``ssp-gym`` command line.

Each subpackage that offers commands has a ``_cli`` module with a ``register(subparsers)``
function adding its subcommands; every subcommand stores its handler as ``func``. Modules are
imported only when the command line is built, so ``ssp-gym --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Sequence
from typing import Any

#: Subpackages whose ``_cli.register`` adds subcommands, in the order they appear in ``--help``.
_COMMAND_MODULES: tuple[str, ...] = (
    "ssp_gym.demo_cli",
    "ssp_gym.envs._cli",
    "ssp_gym.dynamics._cli",
    "ssp_gym.policies._cli",
    "ssp_gym.benchmark._cli",
    "ssp_gym.benchmark.stress_cli",
)


def nogo_arg(text: str | None) -> Any:
    """``--nogo`` values: ``none``, ``sphere``, ``cylinder`` or a JSON zone dict / list (the
    ``nogo=`` argument of the environments, see :mod:`ssp_gym.envs.zones`)."""
    if text is None or text.lower() == "none":
        return None
    if text.strip().startswith(("{", "[")):
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise argparse.ArgumentTypeError(f"--nogo: invalid JSON {text!r}: {exc}") from exc
    if text not in ("sphere", "cylinder"):
        raise argparse.ArgumentTypeError(
            f"--nogo must be none, sphere, cylinder or a JSON zone dict/list, got {text!r}"
        )
    return text


def build_parser() -> argparse.ArgumentParser:
    """Return the full ``ssp-gym`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="ssp-gym",
        description="Safe learning on simulated da Vinci PSM tasks (SSP).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ssp-gym`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
