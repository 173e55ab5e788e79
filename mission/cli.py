"""The ``dropzone`` command line: a thin layer over library functions.

Each sub-command lives in its own module under :mod:`mission.commands` and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (taking the parsed args and
returning an exit code); command modules import their heavy dependencies (torch, the pipeline,
the daemon) inside that function, so ``dropzone --help`` and light commands start fast.  Errors
from the library are translated here, once, into a one-line message and the exit code of their
class (:data:`perception.errors.EXIT_CODES`).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import re
import sys

from perception.errors import DropzoneError, exit_code_for

__all__ = ["main", "build_parser", "DropzoneParser"]

log = logging.getLogger("dropzone")

#: A negative number or a comma-separated list of numbers starting with one (``-7.47,-14.31``):
#: an option's value, never an option name.
_NEGATIVE_VALUE = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?(,[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?)*$")


class _DefaultsFormatter(argparse.HelpFormatter):
    """Help that shows every option's default, except where there is none to show.

    Unlike :class:`argparse.ArgumentDefaultsHelpFormatter` it leaves out ``None`` and the
    ``False`` of a flag, and help texts that already name their default.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("default" in text or default is None or default is argparse.SUPPRESS or default is False
                or isinstance(action, argparse._HelpAction | argparse._VersionAction)):
            return action.help
        return f"{text} (default: %(default)s)"


class DropzoneParser(argparse.ArgumentParser):
    """``ArgumentParser`` that reads ``--target -7.47,-14.31`` as a value and shows defaults in help.

    argparse takes any token that starts with ``-`` and is not a plain number for an option, so a
    coordinate list with a leading minus would be refused; ours has no option that looks like a
    number, so such a token is always a value.  Sub-parsers inherit the class (argparse creates them
    with ``type(self)``).
    """

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", _DefaultsFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._negative_number_matcher = _NEGATIVE_VALUE


def build_parser() -> argparse.ArgumentParser:
    """Parser with every sub-command module found in :mod:`mission.commands`."""
    import mission.commands as commands

    parser = DropzoneParser(prog="dropzone", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        try:
            module = importlib.import_module(f"mission.commands.{info.name}")
        except ImportError as exc:
            # A command whose optional dependency is missing stays listed and says why it cannot run.
            _register_unavailable(sub, info.name, exc)
            continue
        module.register(sub)
    return parser


def _register_unavailable(sub: argparse._SubParsersAction, name: str, exc: Exception) -> None:
    p = sub.add_parser(name, help=f"(unavailable: {exc})")

    def fail(args: argparse.Namespace) -> int:
        print(f"dropzone {name}: unavailable: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1

    p.set_defaults(func=fail)


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dropzone`` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    try:
        return int(args.func(args) or 0)
    except DropzoneError as exc:
        print(f"dropzone {args.command}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return exit_code_for(exc)
    except KeyboardInterrupt:
        print(f"dropzone {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
