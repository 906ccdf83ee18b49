"""The ``ssp-gym`` command line: every command of the package, in one place.

Layout. :func:`main` (the console script) builds one parser from the command modules of this
package, each with a ``register(subparsers)`` function adding its subcommands; every leaf
subcommand stores its handler as ``func``:

* :mod:`~ssp_gym.cli.demo` -- ``demo``;
* :mod:`~ssp_gym.cli.dynamics` -- ``collect``, ``train-dynamics``;
* :mod:`~ssp_gym.cli.policies` -- ``train``, ``export``, ``evaluate``;
* :mod:`~ssp_gym.cli.files` -- ``upgrade-files``;
* :mod:`~ssp_gym.cli.pretrained` -- ``make-pretrained dynamics``, ``make-pretrained policies``;
* :mod:`~ssp_gym.cli.benchmark` -- ``benchmark``; :mod:`~ssp_gym.cli.stress` -- ``stress``;
* :mod:`~ssp_gym.cli.dev` -- ``dev render-docs``.

Every argument type and shared flag (``--overwrite``, ``--device``, ``--seed``,
``--no-progress``) is :mod:`ssp_gym.cli.args`, one copy each.

Developer commands. Commands that maintain the repository rather than use the package (today
``render-docs``, the README's pictures) are subcommands of ``ssp-gym dev``
(:mod:`ssp_gym.cli.dev`): ``ssp-gym --help`` shows them as the one line ``dev``, marked as
developer tools, and ``ssp-gym dev --help`` lists them. They are not hidden, so they stay
findable, and not mixed into the user's list of commands.

Start-up time. Building the parser imports only these modules, the standard library, numpy
and a few constants (no torch, SB3, Minari or PyBullet): each handler imports what it runs when
it runs, with a comment at each such import. ``ssp-gym --help`` therefore costs about what
``import ssp_gym`` (Gymnasium and the env registration) costs.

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
import sys
from collections.abc import Sequence
from typing import NoReturn

from ssp_gym import __version__
from ssp_gym.cli import benchmark, demo, dev, dynamics, files, policies, pretrained, stress

__all__ = ["EXIT_INTERRUPTED", "EXIT_USAGE", "SSPArgumentParser", "build_parser", "main"]

#: The command modules, in the order their commands appear in ``--help`` (``dev`` last).
_COMMAND_MODULES = (demo, dynamics, policies, files, pretrained, benchmark, stress, dev)

#: Exit status of every user error (argparse's own convention).
EXIT_USAGE = 2
#: Exit status after Ctrl-C (128 + SIGINT).
EXIT_INTERRUPTED = 130


class SSPArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line, ``<prog>: error: <message>``.

    argparse prints the whole usage block first; with a dozen options per subcommand that
    buries the message, so the usage is left to ``--help`` (named in the line).
    """

    #: command name (``"train"``, ``"make-pretrained policies"``) -> its parser, groups
    #: included (filled by :func:`build_parser`)
    commands: dict[str, argparse.ArgumentParser]

    def error(self, message: str) -> NoReturn:
        """Print the one-line error and exit with :data:`EXIT_USAGE`."""
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _subcommands(parser: argparse.ArgumentParser, prefix: str = ""
                 ) -> dict[str, argparse.ArgumentParser]:
    """Every (nested) subcommand of ``parser``: full name -> parser."""
    found: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                full = f"{prefix}{name}"
                found[full] = sub
                found.update(_subcommands(sub, full + " "))
    return found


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
    for module in _COMMAND_MODULES:
        module.register(sub)
    parser.commands = _subcommands(parser)
    for name, command in parser.commands.items():
        # the full name, for the error lines: a nested parser's defaults override its group's
        command.set_defaults(command=name)
    return parser


def _user_errors() -> tuple[type[BaseException], ...]:
    # (here, not at the top: start-up time of `ssp-gym --help`; numpy is loaded by now)
    from ssp_gym.validation import MissingDependencyError

    errors: list[type[BaseException]] = [ValueError, TypeError, OSError, MissingDependencyError]
    gym_error = sys.modules.get("gymnasium.error")
    if gym_error is not None:
        errors.append(gym_error.Error)
    return tuple(errors)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ssp-gym`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = pretrained.legacy_argv([a for a in argv if a != "--debug"])
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    command = getattr(args, "command", None) or ""
    if extra:  # reported by the subcommand's parser, so the line names the command
        parser.commands.get(command, parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "func", None) is None:
        parser.commands.get(command, parser).print_help()
        return EXIT_USAGE
    prog = f"ssp-gym {command}"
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
