"""A one-line progress bar on stderr for long runs (sweeps, tuning)."""

from __future__ import annotations

import sys


class Progress:
    def __init__(self, total: int, enabled: bool, unit: str = "traj"):
        self.total, self.done, self.enabled, self.unit = total, 0, enabled, unit

    def update(self, n: int, rate: float | None = None, text: str = ""):
        self.done += n
        if self.enabled:
            frac = self.done / max(self.total, 1)
            bar = "#" * int(30 * frac)
            rate_s = f", {rate:.0f} {self.unit}/s" if rate else ""
            sys.stderr.write(f"\r  [{bar:<30}] {self.done}/{self.total}{rate_s}{text}   ")
            sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")
