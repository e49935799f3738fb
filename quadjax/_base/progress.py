"""Progress on long runs (sweeps, tuning): a tqdm bar on stderr, off unless asked for;
``tqdm.auto`` draws it as a widget in Jupyter. One-line notes (a damaged chunk set aside)
go through :meth:`Progress.write`, which prints above the bar instead of through it."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm


class Progress:
    """``total`` units of work; ``enabled`` False draws nothing (notes still print)."""

    def __init__(self, total: int, enabled: bool, unit: str = "traj"):
        self.unit = unit
        self.bar = tqdm(total=total, disable=not enabled, unit=unit, file=sys.stderr,
                        dynamic_ncols=True, leave=True)  # fmt: skip

    def update(self, n: int, rate: float | None = None, text: str = ""):
        """``n`` more units done; ``rate`` (units/s of the last piece of work, shown beside
        tqdm's own average, which counts resumed work as instant) and ``text`` as postfix."""
        parts = [f"{rate:.0f} {self.unit}/s now"] if rate else []
        parts += [text.lstrip(": ")] if text else []
        if parts:
            self.bar.set_postfix_str(", ".join(parts), refresh=False)
        self.bar.update(n)

    def write(self, message: str):
        tqdm.write(message, file=sys.stderr)

    def close(self):
        self.bar.close()
