"""Progress of a long offline run on stderr, at most once a second (pure)."""

import sys
import time
from typing import Optional, TextIO


class Progress:
    """
    Print 'prog: what 1234/5678 (22%)' to a stream, throttled to once per `period` s.

    On a terminal the line is rewritten in place; otherwise (a log file) one line each time.
    The wall clock only throttles printing: the run's results never depend on it.
    """

    def __init__(self, prog: str, what: str, stream: Optional[TextIO] = None,
                 period: float = 1.0):
        self.prog = prog
        self.what = what
        self.stream = stream or sys.stderr
        self.period = period
        self._last = time.monotonic()
        self._shown = False
        self._tty = bool(getattr(self.stream, 'isatty', lambda: False)())

    def __call__(self, done: int, total: int) -> None:
        """Report that `done` of `total` items are processed (printed when due)."""
        now = time.monotonic()
        if now - self._last < self.period:
            return
        self._last = now
        self._write(done, total)

    def _write(self, done: int, total: int) -> None:
        pct = f' ({100.0 * done / total:.0f}%)' if total else ''
        text = f'{self.prog}: {self.what} {done}/{total}{pct}'
        if self._tty:
            print(f'\r{text}\x1b[K', end='', file=self.stream, flush=True)
        else:
            print(text, file=self.stream, flush=True)
        self._shown = True

    def close(self) -> None:
        """End an in-place line so that later output starts on a fresh line."""
        if self._shown and self._tty:
            print(file=self.stream, flush=True)
        self._shown = False
