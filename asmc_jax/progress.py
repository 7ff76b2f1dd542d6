"""Progress reports: a tqdm bar on a terminal, plain lines in a log file or a pipe.

``progress(total, desc, unit)`` returns an object with ``update(n)``, ``set_postfix(**kw)`` and ``close()``
(also a context manager). When stderr is a terminal it is a tqdm bar on stderr; otherwise it writes one
line ``desc: done/total unit (pct%), elapsed, postfix`` to stderr at most every ``interval`` seconds and
once at the end, with no carriage returns, so a redirected log stays readable.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

#: Seconds between two plain progress lines.
INTERVAL = 10.0


def progress(total: int, desc: str, unit: str = "it", *, initial: int = 0, leave: bool = True,
             interval: float = INTERVAL, **tqdm_kwargs):
    """A progress report of ``total`` units (module docstring); ``tqdm_kwargs`` go to tqdm only."""
    stream = sys.stderr
    if _isatty(stream):
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=leave, file=stream, **tqdm_kwargs)
    return PlainProgress(total, desc, unit, initial=initial, interval=interval, stream=stream, leave=leave)


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class PlainProgress:
    """Plain-text progress: a line every ``interval`` seconds at most, and one at ``close`` unless the last line
    already said it (with ``leave=False``, as tqdm leaves no bar, only where a line was written before)."""

    def __init__(self, total: int, desc: str, unit: str = "it", initial: int = 0, interval: float = INTERVAL,
                 stream=None, leave: bool = True):
        self.total, self.desc, self.unit, self.n, self.interval = total, desc, unit, initial, interval
        self.stream = stream if stream is not None else sys.stderr
        self.leave = leave
        self.postfix: dict = {}
        self._start = self._last = time.monotonic()
        self._closed = self._written = False
        self._said = None  # the count and postfix of the last line written

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._last = now
            self._write(now)

    def set_postfix(self, **kw) -> None:
        self.postfix = kw

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if (self.leave or self._written) and self._said != (self.n, self.postfix):
                self._write(time.monotonic())

    def line(self, now: float | None = None) -> str:
        elapsed = (time.monotonic() if now is None else now) - self._start
        pct = f" ({100.0 * self.n / self.total:.0f}%)" if self.total else ""
        text = f"{self.desc}: {self.n}/{self.total} {self.unit}{pct}, {elapsed:.1f} s elapsed"
        if self.postfix:
            text += ", " + ", ".join(f"{k}={v}" for k, v in self.postfix.items())
        return text

    def _write(self, now: float) -> None:
        self._written, self._said = True, (self.n, dict(self.postfix))
        print(self.line(now), file=self.stream, flush=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
