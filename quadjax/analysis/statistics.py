"""Numpy statistics of metrics: one flight's as plain Python values, and a sweep's table
summarised over its flights (what summary.json holds).

A sweep's summary is computed from its table given whole or as blocks of rows read one at
a time (a large sweep's segment files, :func:`quadjax.analysis.sweep.run_sweep` with
``hold=False``), in memory that does not grow with the flights: a few passes over the
blocks, each holding one block. The percentiles are exact either way, NumPy's linear
interpolation between two order statistics, and each order statistic is found by its
float64 key, 16 bits a pass (:class:`_Select`): a pass counts the values by their next 16
bits among those that share the bits found so far, and the count up to the wanted rank
gives the next 16. The moments are the blocks' sums; they agree with NumPy's one-array
ones to rounding."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from quadjax.loop.metrics import NAMES, TABLE, Metrics, as_reported


def to_python(m: Metrics, controller: str) -> dict:
    """Plain Python values of one flight's metrics (None for a non-finite float), and its
    labels."""
    out: dict[str, Any] = {"controller": controller}
    m = as_reported(m)  # a diverged flight's errors are None, beside diverged True
    for spec in TABLE:
        v = np.asarray(getattr(m, spec.name))
        if spec.kind is bool:
            out[spec.name] = bool(v)
        else:
            x = float(v)
            out[spec.name] = x if np.isfinite(x) else None
    return out


def healthy_rows(rows: np.ndarray, diverged: int) -> np.ndarray:
    """Which of a table's ``rows`` are healthy flights: column ``diverged`` not set."""
    return ~(rows[:, diverged] > 0.5)


def healthy_values(rows: np.ndarray, column: int, diverged: int) -> np.ndarray:
    """Column ``column`` of a table's ``rows`` over the healthy flights
    (:func:`healthy_rows`) where it is finite, as float64: what the summary's statistics
    and the sweep's histograms are taken over."""
    v = np.asarray(rows[:, column][healthy_rows(rows, diverged)], np.float64)
    return v[np.isfinite(v)]


#: The summary's percentiles (p5, p50, p95).
PERCENTILES = (5, 50, 95)
_SIGN = np.uint64(1 << 63)
_DIGIT_BITS = 16


def _keys(x: np.ndarray) -> np.ndarray:
    """Float64 values as uint64 keys in the same order (negative values' bits inverted,
    positive ones' sign bit set)."""
    u = np.ascontiguousarray(x, np.float64).view(np.uint64)
    return np.where(u >= _SIGN, ~u, u | _SIGN)


def _value(key: int) -> float:
    """The float64 value of a key of :func:`_keys`."""
    k = np.uint64(key)
    return float(np.asarray(k & ~_SIGN if k >= _SIGN else ~k, np.uint64).view(np.float64))


class _Select:
    """Exact order statistics of one column given a block at a time, 16 bits of their keys
    (:func:`_keys`) a pass over the blocks: a pass counts the values by their next 16 bits
    among those that share the bits found so far (ranks that share them share the count),
    and the count up to each wanted rank gives its next 16 bits. The first pass needs no
    ranks; :meth:`resolve` after it takes them."""

    LEVELS = 64 // _DIGIT_BITS

    def __init__(self):
        self.level, self.found = 0, {}  # rank -> (the key's bits so far, rank among them)
        self.counts = {0: np.zeros(1 << _DIGIT_BITS, np.int64)}

    def count(self, values: np.ndarray):
        """One block of the pass (float64, no NaN)."""
        keys = _keys(values)
        shift = np.uint64(64 - _DIGIT_BITS * (self.level + 1))
        for prefix, c in self.counts.items():
            mine = keys if self.level == 0 else keys[(keys >> (shift + np.uint64(_DIGIT_BITS)))
                                                     == np.uint64(prefix)]  # fmt: skip
            digits = ((mine >> shift) & np.uint64((1 << _DIGIT_BITS) - 1)).astype(np.int64)
            c += np.bincount(digits, minlength=1 << _DIGIT_BITS)

    def resolve(self, ranks=()):
        """After a pass: the next 16 bits of every rank (0-based, given after the first)."""
        if self.level == 0:
            self.found = {r: (0, r) for r in ranks}
        for r, (prefix, rank) in self.found.items():
            below = np.cumsum(self.counts[prefix])
            digit = int(np.searchsorted(below, rank, side="right"))
            self.found[r] = ((prefix << _DIGIT_BITS) | digit,
                             rank - (int(below[digit - 1]) if digit else 0))  # fmt: skip
        self.level += 1
        self.counts = {p: np.zeros(1 << _DIGIT_BITS, np.int64) for p, _ in self.found.values()}

    def values(self) -> dict:
        assert self.level == self.LEVELS  # every bit found
        return {r: _value(prefix) for r, (prefix, _) in self.found.items()}


def _percentile_ranks(n: int):
    """``np.percentile``'s linear method for :data:`PERCENTILES` of ``n`` values: the
    ranks below and above each virtual index, and the weight between them."""
    virtual = (n - 1) * np.true_divide(np.asarray(PERCENTILES, np.float64), 100)
    lo = np.floor(virtual).astype(np.int64)
    return lo, np.minimum(lo + 1, n - 1), virtual - lo


def _interpolate(x: dict, lo, hi, t) -> list:
    """NumPy's interpolation (``_lerp``) between the order statistics ``x`` (rank -> value)."""
    a, b = np.asarray([x[i] for i in lo]), np.asarray([x[i] for i in hi])
    diff = b - a
    return np.where(t >= 0.5, b - diff * (1 - t), a + diff * t).tolist()


def statistics(values: np.ndarray | Callable[[], Iterable[np.ndarray]], controller: str) -> dict:
    """Statistics over flights of a table whose columns are :data:`NAMES` (one row per
    flight): ``count``, ``diverged`` and, per metric, mean / std / p5 / p50 / p95 / max
    over the healthy flights (the finite values), or for a boolean metric its count and
    fraction over every flight; the labels as they are.

    ``values`` is the table (an array, or a view of a sweep's): each column's healthy
    values are held in turn, with NumPy's mean, std and percentiles. Or it is a function
    that yields the table a block of rows at a time, each call a fresh pass over the same
    blocks: four passes then, each holding one block (see the module docstring)."""
    col = {n: i for i, n in enumerate(NAMES)}
    floats = [m.name for m in TABLE if m.kind is float]
    flags = [m.name for m in TABLE if m.kind is bool]

    def healthy(b, name):
        return healthy_values(b, col[name], col["diverged"])

    def summary(mean, std, p, top) -> dict:
        return {"mean": float(mean), "std": float(std), "p5": float(p[0]), "p50": float(p[1]),
                "p95": float(p[2]), "max": float(top)}  # fmt: skip

    out: dict[str, dict | None] = {}
    if not callable(values):
        table = np.asarray(values)
        if table.ndim != 2 or table.shape[1] != len(NAMES):
            table = np.asarray(table, np.float64).reshape(-1, len(NAMES))
        count, raised = len(table), {n: int((table[:, col[n]] > 0.5).sum()) for n in flags}
        for name in floats:
            v = healthy(table, name)
            out[name] = summary(v.mean(), v.std(), np.percentile(v, PERCENTILES),
                                v.max()) if len(v) else None  # fmt: skip
    else:
        count, raised = 0, dict.fromkeys(flags, 0)
        n, total = dict.fromkeys(floats, 0), dict.fromkeys(floats, 0.0)
        top, squares = dict.fromkeys(floats, -np.inf), dict.fromkeys(floats, 0.0)
        select = {name: _Select() for name in floats}
        for level in range(_Select.LEVELS):
            for b in values():
                for name in floats:
                    if level > 0 and n[name] == 0:
                        continue  # no healthy finite value: None
                    v = healthy(b, name)
                    if level == 0:
                        n[name] += len(v)
                        total[name] += float(v.sum())
                        top[name] = max(top[name], float(v.max())) if len(v) else top[name]
                    elif level == 1:
                        squares[name] += float(((v - total[name] / n[name]) ** 2).sum())
                    select[name].count(v)
                if level == 0:
                    count += len(b)
                    for f in flags:
                        raised[f] += int((b[:, col[f]] > 0.5).sum())
            for name in floats:
                ranks = _percentile_ranks(n[name]) if n[name] else ((), (), ())
                select[name].resolve(sorted({*ranks[0], *ranks[1]}) if level == 0 else ())
        for name in floats:
            if n[name]:
                lo, hi, t = _percentile_ranks(n[name])
                p = _interpolate(select[name].values(), lo, hi, t)
                mean = total[name] / n[name]
                out[name] = summary(mean, np.sqrt(squares[name] / n[name]), p, top[name])
            else:
                out[name] = None
    stats: dict[str, Any] = {"controller": controller}
    for m in TABLE:
        if m.kind is bool:
            stats[m.name] = {"count": raised[m.name],
                             "fraction": raised[m.name] / count if count else None}  # fmt: skip
        else:
            stats[m.name] = out[m.name]
    return {"count": count, "diverged": raised["diverged"], "metrics": stats}
