"""The ``paintlab`` command line (DESIGN.md "Command line"): the root parser and the error policy.

Each module in :data:`COMMANDS` has ``add_commands(subparsers)`` and ``USER_ERRORS`` (the
exceptions printed as one line with exit status 2 instead of a traceback). A command's handler (its ``run``
default) is a function, or ``"module:function"`` where the module is heavy (the server's, the queue's): it is
imported only when that command runs (:func:`load_handler`), so ``paintlab --help`` and the science and rig
commands do not load FastAPI, SQLAlchemy or Redis. Errors are one
line on stderr and a non-zero exit; long commands show progress on stderr (``args.progress``,
a :class:`~paintlab.cli.common.Progress` factory, for the packages' commands).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable

from carpaint.bundle import BundleError
from paintlab import demo
from paintlab.cli import process, render, science
from paintlab.cli.common import CommandError, Progress
from rig_driver import cli as rig_cli
from server import cli as server_cli
from server.schedules import cli as schedule_cli
from workers import cli as worker_cli

COMMANDS = (science, process, render, rig_cli, server_cli, worker_cli, schedule_cli, demo)
DESCRIPTION = 'The ``paintlab`` command line (DESIGN.md "Command line").'


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paintlab", description=DESCRIPTION)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    parser.set_defaults(progress=Progress)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS:
        module.add_commands(sub)
    return parser


def load_handler(run: str | Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """A command's handler: ``run`` itself, or the function that ``"module:function"`` names (imported now)."""
    if not isinstance(run, str):
        return run
    module, _, name = run.partition(":")
    return getattr(importlib.import_module(module), name)


def main(argv: list[str] | None = None) -> int:
    """Run a command; a user-facing error is one line on stderr and exit status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,  # warnings always reach the log
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    errors = tuple(e for m in COMMANDS for e in m.USER_ERRORS)
    try:
        return load_handler(args.run)(args)
    except (CommandError, BundleError, ValueError, OSError, *errors) as error:
        print(f"paintlab {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"paintlab {args.command}: interrupted", file=sys.stderr)
        return 130
