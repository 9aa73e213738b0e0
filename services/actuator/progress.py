"""A progress display on stderr for the long offline jobs (data collection, training).

On a terminal it redraws one line; otherwise (logs, CI) it writes a line at every tenth of the work, so a
log file stays short. It never writes to stdout, which belongs to the command's result.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """``update(done)`` out of ``total`` units, with a label and the elapsed time."""

    def __init__(self, label: str, total: int, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.label = label
        self.total = max(1, total)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._started = time.monotonic()
        self._last_decile = -1
        self._last_draw = 0.0

    def update(self, done: int, note: str = "") -> None:
        if not self.enabled:
            return
        fraction = min(1.0, done / self.total)
        now = time.monotonic()
        text = f"{self.label}: {100 * fraction:5.1f}% ({now - self._started:6.1f} s) {note}"
        if self._tty:
            if now - self._last_draw >= 0.2 or fraction >= 1.0:
                self.stream.write("\r" + text.ljust(100))
                self.stream.flush()
                self._last_draw = now
            return
        decile = int(10 * fraction)
        if decile > self._last_decile:
            self._last_decile = decile
            self.stream.write(text + "\n")
            self.stream.flush()

    def line(self, text: str) -> None:
        """A whole line of its own (e.g. one training epoch)."""
        if not self.enabled:
            return
        if self._tty:
            self.stream.write("\r" + " " * 100 + "\r")
        self.stream.write(f"{self.label}: {text}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._tty:
            self.stream.write("\n")
            self.stream.flush()
