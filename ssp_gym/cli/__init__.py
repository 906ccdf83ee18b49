"""The ``ssp-gym`` command line.

Each subpackage that offers commands has a ``_cli`` module with a ``register(subparsers)``
function adding its subcommands; every subcommand stores its handler as ``func``. Modules are
imported only when the command line is built, so ``ssp-gym --help`` stays fast. Argument types
shared by the subcommands live in :mod:`ssp_gym.cli_args`.

User errors. A bad argument, or a :class:`ValueError`, :class:`TypeError`, :class:`OSError`,
:class:`~ssp_gym.validation.MissingDependencyError` or Gymnasium error raised while a command
runs (an unknown env id, a missing file, a malformed config, an existing output, a missing
optional package ...), prints one line ``ssp-gym <cmd>: error: <message>`` on stderr and exits with
status 2, without a traceback: those messages already say what to fix. ``--debug`` (anywhere
on the command line) shows the traceback instead. Any other exception is a bug and keeps its
traceback. Ctrl-C exits with status 130.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from ssp_gym import __version__
from ssp_gym.cli_args import nogo_arg

__all__ = ["EXIT_USAGE", "SSPArgumentParser", "build_parser", "main", "nogo_arg"]

#: Subpackages whose ``_cli.register`` adds subcommands, in the order they appear in ``--help``.
_COMMAND_MODULES: tuple[str, ...] = (
    "ssp_gym.demo_cli",
    "ssp_gym.envs._cli",
    "ssp_gym.dynamics._cli",
    "ssp_gym.policies._cli",
    "ssp_gym.benchmark._cli",
    "ssp_gym.benchmark.stress_cli",
)

#: Exit status of every user error (argparse's own convention).
EXIT_USAGE = 2
#: Exit status after Ctrl-C (128 + SIGINT).
EXIT_INTERRUPTED = 130


class SSPArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line, ``<prog>: error: <message>``.

    argparse prints the whole usage block first; with a dozen options per subcommand that
    buries the message, so the usage is left to ``--help`` (named in the line).
    """

    #: subcommand name -> its parser (filled by :func:`build_parser`)
    commands: dict[str, argparse.ArgumentParser]

    def error(self, message: str) -> NoReturn:
        """Print the one-line error and exit with :data:`EXIT_USAGE`."""
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> SSPArgumentParser:
    """Return the full ``ssp-gym`` argument parser."""
    parser = SSPArgumentParser(
        prog="ssp-gym",
        description="Safe learning on simulated da Vinci PSM tasks (SSP).",
    )
    parser.add_argument("--version", action="version", version=f"ssp-gym {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (also accepted after the command)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    parser.commands = dict(sub.choices)
    return parser


def _user_errors() -> tuple[type[BaseException], ...]:
    from ssp_gym.validation import MissingDependencyError  # (numpy only, imported by now)

    errors: list[type[BaseException]] = [ValueError, TypeError, OSError, MissingDependencyError]
    gym_error = sys.modules.get("gymnasium.error")
    if gym_error is not None:
        errors.append(gym_error.Error)
    return tuple(errors)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ssp-gym`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # reported by the subcommand's parser, so the line names the command
        command = parser.commands.get(getattr(args, "command", None) or "", parser)
        command.error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "func", None) is None:
        parser.print_help()
        return EXIT_USAGE
    prog = f"ssp-gym {args.command}"
    try:
        result = args.func(args)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except _user_errors() as exc:
        if debug:
            raise
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"{prog}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
