"""``paintlab``: the science commands of :mod:`carpaint.cli` plus the rig's (``paintlab rig ...``)."""

from __future__ import annotations

import sys

from carpaint import cli as carpaint_cli
from rig_driver import cli as rig_cli


def main(argv: list[str] | None = None) -> int:
    return carpaint_cli.main(argv, extensions=(rig_cli.add_commands,), errors=rig_cli.USER_ERRORS)


if __name__ == "__main__":
    sys.exit(main())
