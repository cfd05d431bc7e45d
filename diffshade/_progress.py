"""A one-line progress bar on stderr: ``samples 37/200 [=====>    ] 2.1 s``.

Used by ``diffshade fit-batch`` and ``python -m data_synth``.

On a terminal it is redrawn in place (at most ten times a second); elsewhere (a log
file, a pipe) it stays quiet until the final line.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

WIDTH = 30


def bar(done: int, total: int, width: int = WIDTH) -> str:
    """``[=====>    ]`` for ``done`` of ``total``."""
    if total <= 0:
        return "[" + "=" * width + "]"
    filled = min(width, done * width // total)
    head = ">" if filled < width else ""
    return "[" + ("=" * filled + head).ljust(width)[:width] + "]"


class Progress:
    """Progress of ``total`` items, named ``label``; ``update(done)`` after each,
    ``close(done, note)`` at the end."""

    def __init__(
        self,
        total: int,
        enabled: bool = True,
        stream: TextIO | None = None,
        label: str = "samples",
    ):
        self.total = total
        self.label = label
        self.enabled = enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = enabled and bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self.shown = 0.0

    def line(self, done: int) -> str:
        seconds = time.perf_counter() - self.start
        return f"{self.label} {done}/{self.total} {bar(done, self.total)} {seconds:.1f} s"

    def update(self, done: int) -> None:
        now = time.perf_counter()
        if self.tty and (now - self.shown >= 0.1 or done == self.total):
            self.shown = now
            self.stream.write("\r" + self.line(done))
            self.stream.flush()

    def close(self, done: int, note: str = "") -> None:
        if not self.enabled:
            return
        text = self.line(done) + (f" ({note})" if note else "")
        self.stream.write(("\r" if self.tty else "") + text + "\n")
        self.stream.flush()
