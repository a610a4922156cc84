"""``paintlab``: the science commands of :mod:`carpaint.cli`, the rig's (``paintlab rig ...``) and the server's."""

from __future__ import annotations

import sys

from carpaint import cli as carpaint_cli
from rig_driver import cli as rig_cli
from server import cli as server_cli


def main(argv: list[str] | None = None) -> int:
    return carpaint_cli.main(argv, extensions=(rig_cli.add_commands, server_cli.add_commands),
                             errors=rig_cli.USER_ERRORS + server_cli.USER_ERRORS)


if __name__ == "__main__":
    sys.exit(main())
