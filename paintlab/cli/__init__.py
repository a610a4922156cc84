"""``paintlab``: the science commands of :mod:`carpaint.cli`, and the rig's, the server's, the workers' and the demo.

Each module in ``COMMANDS`` has ``add_commands(subparsers)`` and ``USER_ERRORS`` (the
exceptions printed as one line with exit status 2 instead of a traceback).
"""

from __future__ import annotations

import sys

from carpaint import cli as carpaint_cli
from paintlab import demo
from rig_driver import cli as rig_cli
from server import cli as server_cli
from server.schedules import cli as schedule_cli
from workers import cli as worker_cli

COMMANDS = (rig_cli, server_cli, worker_cli, schedule_cli, demo)


def main(argv: list[str] | None = None) -> int:
    return carpaint_cli.main(argv, extensions=tuple(m.add_commands for m in COMMANDS),
                             errors=tuple(e for m in COMMANDS for e in m.USER_ERRORS))


if __name__ == "__main__":
    sys.exit(main())
