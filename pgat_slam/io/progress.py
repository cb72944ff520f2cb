"""Progress for logs and pipes: plain lines where a live (rich) bar would show nothing until the end."""

from __future__ import annotations

import sys
import time


class PlainProgress:
    """Progress as plain lines on stderr, every ``every_frac`` of the scans or ``every_s`` seconds, whichever
    comes first: for logs and pipes, where a live bar shows nothing until the end."""

    def __init__(self, name: str, total: int, every_s: float = 10.0, every_frac: float = 0.05, stream=None,
                 unit: str = "scans"):
        self.name, self.total, self.every_s, self.unit = name, total, every_s, unit
        self.step = max(1, int(round(total * every_frac)))
        self.stream = stream
        self.t0 = self.last = time.monotonic()
        self.next_count = self.step

    def update(self, done: int, info: str = "") -> None:
        now = time.monotonic()
        if done < self.total and done < self.next_count and now - self.last < self.every_s:
            return
        self.last, self.next_count = now, done + self.step
        pct = 100.0 * done / self.total if self.total else 100.0
        line = f"{self.name}: {done}/{self.total} {self.unit} ({pct:.0f}%), {now - self.t0:.0f} s" + (f", {info}" if info else "")
        stream = self.stream or sys.stderr
        print(line, file=stream, flush=True)
