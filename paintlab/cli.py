"""``paintlab``: the science commands of :mod:`carpaint.cli`, and the rig's, the server's and the workers'."""

from __future__ import annotations

import sys

from carpaint import cli as carpaint_cli
from rig_driver import cli as rig_cli
from server import cli as server_cli
from server.schedules import cli as schedule_cli
from workers import cli as worker_cli


def main(argv: list[str] | None = None) -> int:
    return carpaint_cli.main(argv, extensions=(rig_cli.add_commands, server_cli.add_commands, worker_cli.add_commands,
                                               schedule_cli.add_commands),
                             errors=rig_cli.USER_ERRORS + server_cli.USER_ERRORS + worker_cli.USER_ERRORS
                             + schedule_cli.USER_ERRORS)


if __name__ == "__main__":
    sys.exit(main())
