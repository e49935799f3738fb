"""Numpy statistics of metrics: one flight's as plain Python values, and a sweep's table
summarised over its flights (what summary.json holds)."""

from __future__ import annotations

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


def statistics(values: np.ndarray, controller: str) -> dict:
    """Statistics over flights of a table whose columns are :data:`NAMES` (one row per
    flight): ``count``, ``diverged`` and, per metric, mean / std / p5 / p50 / p95 / max
    over the healthy flights (the finite values), or for a boolean metric its count and
    fraction over every flight; the labels as they are.

    One column at a time: beside the table (a view of a sweep's, not copied) it holds one
    column's healthy values, 8 bytes a flight, so a sweep of 10^6 flights summarises in
    about 16 MB more rather than twice its table."""
    values = np.asarray(values)
    if values.ndim != 2 or values.shape[1] != len(NAMES):
        values = np.asarray(values, np.float64).reshape(-1, len(NAMES))
    col = {n: i for i, n in enumerate(NAMES)}
    diverged = values[:, col["diverged"]] > 0.5
    stats: dict[str, Any] = {"controller": controller}
    for spec in TABLE:
        if spec.kind is bool:
            flag = values[:, col[spec.name]] > 0.5
            stats[spec.name] = {"count": int(flag.sum()),
                                "fraction": float(flag.mean()) if len(flag) else None}  # fmt: skip
            continue
        v = np.asarray(values[:, col[spec.name]][~diverged], np.float64)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            stats[spec.name] = None
            continue
        p5, p50, p95 = np.percentile(v, [5, 50, 95])
        stats[spec.name] = {"mean": float(v.mean()), "std": float(v.std()), "p5": float(p5),
                            "p50": float(p50), "p95": float(p95), "max": float(v.max())}  # fmt: skip
    return {"count": int(len(values)), "diverged": int(diverged.sum()), "metrics": stats}
