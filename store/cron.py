"""Cron expressions of schedules: five fields (minute hour day-of-month month day-of-week) or a
``@daily``-style nickname, evaluated in UTC with croniter.
"""

from __future__ import annotations

import datetime as dt

from croniter import CroniterBadDateError, CroniterError, croniter

NICKNAMES = ("@yearly", "@annually", "@monthly", "@weekly", "@daily", "@midnight", "@hourly")


class CronError(ValueError):
    """A cron expression that is malformed, out of range or never fires."""


def validate_cron(expression: str, *, now: dt.datetime | None = None) -> str:
    """The expression, normalised (single spaces), if it is valid and fires at least once; else :class:`CronError`."""
    text = " ".join(expression.split())
    if text.startswith("@"):
        if text.lower() not in NICKNAMES:
            raise CronError(f"unknown cron nickname {text!r}; valid: {', '.join(NICKNAMES)}")
        text = text.lower()
    elif len(text.split(" ")) != 5:
        raise CronError(f"a cron expression has five fields (minute hour day-of-month month day-of-week), "
                        f"got {len(text.split())} in {text!r}; e.g. '0 3 * * *' for 03:00 UTC every day")
    if not croniter.is_valid(text):
        try:
            croniter(text)
        except (CroniterError, ValueError) as error:
            raise CronError(f"invalid cron expression {text!r}: {error}") from None
        raise CronError(f"invalid cron expression {text!r}")
    next_time(text, now=now)  # raises if it never fires (e.g. 30 February)
    return text


def next_time(expression: str, *, now: dt.datetime | None = None) -> dt.datetime:
    """The first time after ``now`` (UTC) that ``expression`` fires."""
    start = (now or dt.datetime.now(dt.UTC)).astimezone(dt.UTC)
    try:
        value = croniter(expression, start).get_next(dt.datetime)
    except CroniterBadDateError:
        raise CronError(f"the cron expression {expression!r} never fires") from None
    except (CroniterError, ValueError) as error:
        raise CronError(f"invalid cron expression {expression!r}: {error}") from None
    return value.astimezone(dt.UTC)
