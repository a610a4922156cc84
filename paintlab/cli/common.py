"""What every command of ``paintlab`` shares: the user-facing error, the progress counter, argument types."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class Progress:
    """A one-line progress counter on stderr (rewritten in place on a terminal)."""

    def __init__(self, label: str):
        self.label = label
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def __call__(self, done: int, total: int) -> None:
        now = time.monotonic()
        if done != total and now - self.last < (0.2 if self.tty else 5.0):
            return
        self.last = now
        line = f"{self.label}: {done}/{total} ({100 * done / total:.0f}%)"
        if self.tty:
            sys.stderr.write("\r" + line + ("\n" if done == total else ""))
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def stage_progress(label: str) -> Callable[[str, int, int], None]:
    """``report(stage, done, total)``: one :class:`Progress` per stage, labelled ``"<label> <stage>"``."""
    bars: dict[str, Progress] = {}

    def report(stage: str, done: int, total: int) -> None:
        bars.setdefault(stage, Progress(f"{label} {stage}"))(done, total)

    return report


def resolution(text: str) -> tuple[int, int]:
    """The argument type of ``--resolution``: ``N`` or ``WxH``, sides at least 2."""
    try:
        parts = [int(v) for v in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or WxH, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 2:
        raise argparse.ArgumentTypeError(f"expected N or WxH with sides >= 2, got {text!r}")
    return parts[0], parts[1]
