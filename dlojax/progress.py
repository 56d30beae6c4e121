"""A small progress bar for long recordings: frames done, frames per second, time left.

It writes one self-overwriting line to a stream (stderr by default) and is silent when the
stream is not a terminal, unless forced, so that logs and pipes stay clean.
"""

from __future__ import annotations

import sys
import time

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour) of a non-negative duration."""
    if seconds != seconds or seconds in (float("inf"), float("-inf")):
        return "?"
    s = int(round(max(seconds, 0.0)))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Progress over ``total`` frames.

    Args:
        total: number of frames to do.
        label: text in front of the bar.
        waiting: text drawn at once in place of the rate, until the first frames are done
            (e.g. ``"compiling"``: what the wait before them is).
        stream: where to write; default ``sys.stderr``.
        enabled: True to always draw, False never, None (default) only on a terminal.
        min_interval: seconds between redraws (the last one is always drawn).
        clock: a function returning seconds (replaceable in tests).

    Example:
        >>> with Progress(1000, enabled=False) as bar:
        ...     for _ in range(10):
        ...         bar.update(100)
    """

    width = 24

    def __init__(self, total, label="frames", stream=None, enabled=None, min_interval=0.2,
                 clock=time.monotonic, waiting=None):
        self.total, self.label, self.waiting = int(total), label, waiting
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled, self.min_interval, self.clock = enabled, min_interval, clock
        self.done, self.start = 0, clock()
        self._first = None  # (time, frames) at the first update: excludes start-up
        self._last_draw = -float("inf")
        self._drawn = False

    @property
    def rate(self) -> float:
        """Frames per second since the first update (so that start-up and compilation,
        paid before the first frames are done, do not distort the time left)."""
        now = self.clock()
        if self._first is not None and now > self._first[0] and self.done > self._first[1]:
            return (self.done - self._first[1]) / (now - self._first[0])
        dt = now - self.start
        return self.done / dt if dt > 0 else 0.0

    def line(self) -> str:
        """The text of the bar now, e.g.
        ``label  42% |##########..............| 420/1000 1,200 frames/s ETA 0:01``."""
        frac = self.done / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        if self.waiting and self._first is not None and self.done == self._first[1]:
            # only the wait is measured yet: a rate from it would say nothing of the rest
            return (f"{self.label} {frac:4.0%} |{'#' * fill}{'.' * (self.width - fill)}| "
                    f"{self.done}/{self.total} ({self.waiting.split(' ')[0]} done) ETA ?")
        rate = self.rate
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        return (
            f"{self.label} {frac:4.0%} |{'#' * fill}{'.' * (self.width - fill)}| "
            f"{self.done}/{self.total} {rate:,.0f} frames/s ETA {format_duration(eta)}"
        )

    def update(self, n: int) -> None:
        """Counts ``n`` more frames done and redraws if due."""
        self.done = min(self.done + int(n), self.total)
        now = self.clock()
        if self._first is None:
            self._first = (now, self.done)
        if self.enabled and (now - self._last_draw >= self.min_interval or self.done == self.total):
            self._last_draw = now
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
            self._drawn = True

    def skip(self, n: int) -> None:
        """Counts ``n`` frames done earlier (a resumed run's) without timing them: the rate
        stays that of the frames done now."""
        self.done = min(self.done + int(n), self.total)
        if self._first is not None:
            self._first = (self._first[0], self._first[1] + int(n))

    def say(self, text: str, file=None) -> None:
        """Prints a line (to ``file``, default stdout) above the bar: the bar's line is
        cleared first and drawn again at the next update."""
        file = sys.stdout if file is None else file
        if self.enabled and self._drawn:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._last_draw = -float("inf")
        print(text, file=file, flush=True)

    def close(self) -> None:
        """Ends the line (with the final count, elapsed time and the wait before the first
        frames where it was long) if anything was drawn."""
        if self.enabled and self._drawn:
            now = self.clock()
            elapsed = format_duration(now - self.start)
            text = self.line()[: self.line().rfind(" ETA")]
            text = text.replace(f" ({(self.waiting or ' ').split(' ')[0]} done)", "")
            wait = "" if self._first is None else self._first[0] - self.start
            if wait and self.waiting and wait >= 1.0:
                elapsed += (f" ({format_duration(wait)} to the first frames: "
                            f"{self.waiting.split(' ')[0]})")
            self.stream.write(f"\r{text} in {elapsed}\x1b[K\n")
            self.stream.flush()

    def __enter__(self):
        if self.enabled and self.waiting:
            self.stream.write(f"\r{self.label}   0% |{'.' * self.width}| 0/{self.total} "
                              f"{self.waiting}\x1b[K")
            self.stream.flush()
            self._drawn = True
        return self

    def __exit__(self, *exc):
        self.close()
        return False
