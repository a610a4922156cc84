"""``paintlab scheduler`` (the process that runs due schedules) and ``paintlab reprocess`` (one run, now).

Only the parsers are here: the handlers are named as ``"server.schedules.commands:<function>"`` and loaded when
they run (:func:`paintlab.cli.load_handler`), so the other ``paintlab`` commands do not load the server and the queue.
"""

from __future__ import annotations


class ScheduleCommandError(Exception):
    """A user-facing failure of a schedule command: printed as one line, exit status 2."""


USER_ERRORS = (ScheduleCommandError,)


def add_commands(sub) -> None:
    p = sub.add_parser("scheduler", help="run due schedules (scheduled batch reprocessing) and queued runs")
    p.add_argument("--poll", type=float, default=5.0, help="seconds between looks for due schedules (default 5)")
    p.add_argument("--once", action="store_true", help="one look: run what is due, then exit")
    p.set_defaults(run="server.schedules.commands:scheduler")
    p = sub.add_parser("reprocess", help="re-run a stage now for every material a filter selects; print the report")
    p.add_argument("--stage", default="fit", help="the stage to re-run (default fit)")
    p.add_argument("--filter", help='materials, as JSON: e.g. \'{"pipeline_version_below": "0.2.0"}\', '
                                    '\'{"tags": ["metallic"], "paint_code": "LY7W"}\' (default: all)')
    p.add_argument("--wait", type=float, default=24 * 3600.0, help="seconds to wait for the jobs (default 1 day)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(run="server.schedules.commands:reprocess")
