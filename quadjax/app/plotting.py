"""Figures in the layout of the paper's (Figs 5-18): tracking, attitude, forces, 3-D path,
battery (Fig 9) and gust (Fig 10); sweep distributions, tuning loss, battery discharge.

Builders only: each returns matplotlib figures and writes nothing (:mod:`quadjax.app.reports`
saves them). ``import quadjax`` does not import this module, so matplotlib loads only
when a figure is asked for, and it never switches the backend (the CLI, which is headless,
chooses Agg itself).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from quadjax._base.validation import check_count, fail
from quadjax.analysis.statistics import healthy_rows, healthy_values
from quadjax.loop import metrics

#: Fixed margins (figure fractions) for the figures a sweep writes, in place of
#: ``tight_layout``, which measures every tick label by drawing the figure once more. With
#: them and the titles' fixed height, a sweep's report took 0.98-1.10 s of the README's
#: command instead of 1.29-1.48 s (docs/performance.md#process). They fit those figures' sizes and
#: labels (tested); the other figures keep ``tight_layout``.
SINGLE_PANEL = {"left": 0.12, "right": 0.97, "bottom": 0.14, "top": 0.90}
GRID_2X3 = {"left": 0.06, "right": 0.98, "bottom": 0.06, "top": 0.88, "wspace": 0.28,
            "hspace": 0.38}  # fmt: skip


def _percentiles(a, q):
    """``np.nanpercentile(a, q, axis=0)``, the same numbers; where ``a`` has no NaN (no
    flight diverged) by ``np.percentile``, which does all the columns at once instead of one
    by one (1 ms against 50 ms for an envelope of 32 x 601)."""
    a = np.asarray(a)
    return np.nanpercentile(a, q, axis=0) if np.isnan(a).any() else np.percentile(a, q, axis=0)


def _finish(fig, ax, xlabel, ylabel, title, legend=True, margins=None):
    """The labels, legend, grid and layout every single-panel figure here ends with:
    ``margins`` (``subplots_adjust``'s) if given, else ``tight_layout``."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    # a fixed layout also fixes the title's height: matplotlib otherwise measures the
    # axes' tick labels to lift it above them, at every draw
    ax.set_title(title, **({} if margins is None else {"y": 1.0}))
    if legend:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if margins is None:
        fig.tight_layout()
    else:
        fig.subplots_adjust(**margins)
    return fig


def _tracking(t, actual, desired, labels, units, title):
    fig, axes = plt.subplots(len(labels), 1, figsize=(7, 2.2 * len(labels)), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, desired[:, i], "r--", lw=1.2, label="desired")
        ax.plot(t, actual[:, i], "b", lw=1.0, label="actual")
        ax.set_ylabel(f"{labels[i]} [{units}]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def position_figure(s, title="Position tracking"):
    return _tracking(s["t"], s["pos"], s["pos_ref"], ("x", "y", "z"), "m", title)


def attitude_figure(s, title="Attitude tracking"):
    deg = np.degrees
    return _tracking(
        s["t"], deg(s["att"]), deg(s["att_ref"]), ("phi", "theta", "psi"), "deg", title
    )


def _stacked(t, series, labels, title):
    """One panel per time series, sharing the time axis."""
    fig, axes = plt.subplots(len(series), 1, figsize=(7, 2.2 * len(series)), sharex=True)
    for ax, y, label in zip(axes, series, labels, strict=True):
        ax.plot(t, y, "b", lw=1.0)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def forces_figure(s, title="Rotor forces"):
    return _stacked(s["t"], s["forces"].T, [f"F{j + 1} [N]" for j in range(4)], title)


def path_figure(s, title="3-D path"):
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*s["pos_ref"].T, "r--", lw=1.2, label="desired")
    ax.plot(*s["pos"].T, "b", lw=1.0, label="actual")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def battery_figure(s, title="Battery (paper Fig. 9)"):
    series = (s["current"], s["voltage"], s["soc"])
    return _stacked(s["t"], series, ("I_bat [A]", "V_bat [V]", "SOC [%]"), title)


def gust_figure(s, title="Dryden gust velocities (paper Fig. 10)"):
    return _stacked(s["t"], s["gust"].T, [f"gust {a} [m/s]" for a in "XYZ"], title)


def flight_figures(arrays: dict, scenario: int, wind: bool) -> dict:
    """All figures of one flight, by file stem. ``arrays`` is :meth:`Flight.arrays`."""
    tag = f"scenario {scenario}"
    figs = {
        "position": position_figure(arrays, f"Position tracking, {tag}"),
        "attitude": attitude_figure(arrays, f"Attitude tracking, {tag}"),
        "forces": forces_figure(arrays, f"Rotor forces, {tag}"),
        "path3d": path_figure(arrays, f"3-D path, {tag}"),
        "battery": battery_figure(arrays, f"Battery, {tag}"),
    }
    if wind:
        figs["gust"] = gust_figure(arrays, f"Dryden gust, {tag}")
    return figs


def _histograms(blocks, columns, names, bins: int = 30) -> tuple:
    """The healthy flights' histograms of the columns ``names`` (counts and edges, as
    ``np.histogram(x, bins)`` gives them for each column's finite values), with the
    healthy and all flights' counts, from ``blocks()`` of the table's rows: two passes (the
    ranges, then the counts), one block in memory at a time."""
    col = {c: i for i, c in enumerate(columns)}
    lo, hi = dict.fromkeys(names, np.inf), dict.fromkeys(names, -np.inf)
    n_all = n_ok = 0

    def healthy(b, name):
        return healthy_values(b, col[name], col["diverged"])

    for b in blocks():
        n_all, n_ok = n_all + len(b), n_ok + int(healthy_rows(b, col["diverged"]).sum())
        for name in names:
            v = healthy(b, name)
            if len(v):
                lo[name], hi[name] = min(lo[name], v.min()), max(hi[name], v.max())
    edges = {n: np.histogram_bin_edges([lo[n], hi[n]] if lo[n] <= hi[n] else [], bins)
             for n in names}  # fmt: skip
    counts = {n: np.zeros(bins, np.int64) for n in names}
    for b in blocks():
        for name in names:
            counts[name] += np.histogram(healthy(b, name), edges[name])[0]
    return {n: (counts[n], edges[n]) for n in names}, n_ok, n_all


def sweep_figures(table, columns, envelope=None, endurance=None) -> dict:
    """Distributions of the errors and energy; error envelope over time (percentile bands);
    the endurance's distribution, with ``endurance``'s p5 / p50 / p95 marked where given
    (the summary's statistics of ``endurance_min``). ``table``: the sweep's table, or a
    function that yields its rows a block at a time
    (:meth:`quadjax.analysis.sweep.SweepResult.blocks`): the histograms are counted a block
    at a time, and the table is never copied whole."""
    blocks = table if callable(table) else lambda: iter((table,))
    names = ("rms_x", "rms_y", "rms_z", "rms_yaw", "max_pos_err", "energy_j")
    more = ("endurance_min",) if "endurance_min" in columns else ()
    hists, n_ok, n_all = _histograms(blocks, columns, names + more)
    figs = {}
    fig, axes = plt.subplots(2, 3, figsize=(11, 6))
    for ax, name in zip(axes.flat, names, strict=True):
        ax.stairs(*hists[name], fill=True, color="tab:blue", alpha=0.8)
        ax.set_title(name, y=1.0)  # a fixed height (see _finish)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{n_ok} trajectories ({n_all - n_ok} diverged)")
    fig.subplots_adjust(**GRID_2X3)
    figs["distributions"] = fig
    if envelope is not None and len(envelope["pos_err"]):
        t, e = envelope["t"], envelope["pos_err"]
        fig, ax = plt.subplots(figsize=(7, 3.5))
        p5, p25, p50, p75, p95 = _percentiles(e, [5, 25, 50, 75, 95])
        ax.fill_between(t, p5, p95, alpha=0.25, color="tab:blue", label="5-95 %")
        ax.fill_between(t, p25, p75, alpha=0.45, color="tab:blue", label="25-75 %")
        ax.plot(t, p50, "b", lw=1.2, label="median")
        ax.set_yscale("log")
        figs["envelope"] = _finish(fig, ax, "t [s]", "|position error| [m]",
                                   f"Error envelope over the first {e.shape[0]} trajectories",
                                   margins=SINGLE_PANEL)  # fmt: skip
    if more and hists["endurance_min"][0].sum():
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.stairs(*hists["endurance_min"], fill=True, color="tab:green", alpha=0.8)
        for q, ls in ((5, ":"), (50, "-"), (95, "--")):
            x = None if endurance is None else endurance[f"p{q}"]
            if x is not None:
                ax.axvline(x, color="k", ls=ls, lw=1, label=f"p{q} {x:.1f} min")
        figs["endurance"] = _finish(fig, ax, "endurance at the flight's mean power [min]",
                                    "flights", "Endurance to the battery cut-off",
                                    legend=bool(endurance), margins=SINGLE_PANEL)  # fmt: skip
    return figs


def discharge_figure(result: dict, title: str = ""):
    """Voltage, SOC and current of a stand-alone discharge (:func:`quadjax.models.discharge.discharge_to_cutoff`)."""
    t = result["t"] / 60.0
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    axes[0].plot(t, result["voltage"], "b")
    axes[0].axhline(result["v_cutoff"], color="r", ls="--", lw=1, label="cut-off")
    axes[0].set_ylabel("voltage [V]")
    axes[0].legend(fontsize=8)
    axes[1].plot(t, result["soc"], "g")
    axes[1].set_ylabel("SOC [%]")
    axes[2].plot(t, result["current"], "k")
    axes[2].set_ylabel("current [A]")
    axes[2].set_xlabel("t [min]")
    for ax in axes:
        ax.grid(alpha=0.3)
    if result["time_to_cutoff_s"] is not None:
        title = f"{title} cut-off after {result['time_to_cutoff_s'] / 60:.1f} min".strip()
    fig.suptitle(title + f", {result['energy_wh']:.2f} Wh delivered")
    fig.tight_layout()
    return fig


def loss_figure(history):
    """Training and validation loss against the optimisation step."""
    fig, ax = plt.subplots(figsize=(7, 4))
    tr = [(r["step"], r["train_loss"]) for r in history if r["train_loss"] is not None]
    va = [(r["step"], r["val_loss"]) for r in history if r["val_loss"] is not None]
    if tr:
        ax.plot(*zip(*tr, strict=True), "b.-", label="training loss (batch mean)")
    ax2 = ax.twinx()
    if va:
        ax2.plot(*zip(*va, strict=True), "ro-", label="validation score (mean position rms [m])")
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("training loss", color="b")
    ax2.set_ylabel("validation score", color="r")
    fig.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def tuning_report_figure(report: dict):
    """Left: the validation score (held-out draws) against flights simulated, per run.
    Right: the held-out per-flight position rms of the paper's gains at every realism level
    and of every run at the level it was trained at."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(15, 5), width_ratios=(1, 1.6))
    colours = plt.cm.tab20(np.linspace(0, 1, 20))
    styles = {"off": "-", "cited": "--", "harsh": ":"}
    for i, r in enumerate(report["runs"]):
        pts = [(h["flights"], h["val_loss"]) for h in r["history"] if h["val_loss"] is not None]
        a1.plot(*zip(*pts, strict=True), styles.get(r["realism"], "-"), marker="o", ms=3,
                color=colours[(2 * i) % 20 + (i // 10) % 2], label=r["label"])  # fmt: skip
    a1.set_xlabel("flights simulated")
    a1.set_ylabel("validation score (mean position rms [m]; a mixture: its mean)")
    a1.set_title("Held-out cost against flights simulated", fontsize=10)
    a1.grid(alpha=0.3)
    a1.legend(fontsize=7)
    data, labels = [], []
    for key in report["paper"]:  # the realism levels, each with the sets trained at it
        data.append(report["paper"][key]["pos_rms"])
        labels.append(f"paper\n{key}")
        for r in report["runs"]:
            if r["realism"] == key:
                data.append(r["held_out"][key]["pos_rms"])
                labels.append(f"{r['label']}\n{key}")
    a2.boxplot(data, whis=(5, 95), showfliers=True)
    top = max(float(np.percentile(np.concatenate(data), 99.5)) * 1.3, 0.1)
    a2.set_ylim(0, top)  # a few diverging flights would squash every box
    clipped = sum(int(np.sum(np.asarray(d) > top)) for d in data)
    if clipped:
        a2.text(0.99, 0.97, f"{clipped} flights above {top:.2f} m not shown",
                transform=a2.transAxes, ha="right", va="top", fontsize=7)  # fmt: skip
    a2.set_xticks(range(1, len(labels) + 1), labels, fontsize=7, rotation=30)
    a2.set_ylabel("held-out position rms per flight [m]")
    n = report["settings"]["held_out_count"]
    a2.set_title(f"Before and after, {n} held-out flights, judged as trained (off: the paper's "
                 "model; cited / harsh: noise and rotor lag)", fontsize=9)  # fmt: skip
    a2.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig


def compare_figures(result) -> dict:
    """Position-rms distributions per controller and gains (scenario 2), and the p95
    envelope of the position error over time."""
    envs, pos_rms = result.envelopes, result.pos_rms
    keys = list(pos_rms)
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(keys)), 4))
    data = [pos_rms[k] for k in keys]
    ax.boxplot(data, whis=(5, 95), showfliers=True)
    ax.set_xticks(range(1, len(keys) + 1), [f"{c}\n{g}" for c, g in keys])
    title = f"Scenario 2, {len(data[0])} gusts x inertia draws (whiskers 5-95 %)"
    figs = {"errors": _finish(fig, ax, "", "position rms after 10 s [m]", title, legend=False)}
    if not envs:  # no flights recorded (envelope 0)
        return figs
    fig, ax = plt.subplots(figsize=(7, 4))
    for k in keys:
        e = envs[k]
        ax.plot(e["t"], _percentiles(e["pos_err"], 95), label=f"{k[0]} ({k[1]})")
    ax.set_yscale("log")
    figs["envelope"] = _finish(fig, ax, "t [s]", "p95 |position error| [m]",
                               "p95 envelope over the first flights of the sweep")  # fmt: skip
    return figs


def worst_case_figure(history, baselines, margin: str, unit: str):
    """The search's worst margin so far against flights simulated, beside the worst of
    random sampling at its own budget(s)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    fl = [h["flights"] for h in history]
    ax.plot(fl, [h["best_margin"] for h in history], "r.-", label="gradient search (worst so far)")
    for b, c in zip(baselines, ("k", "0.5", "0.7"), strict=False):
        ax.axhline(b["worst"], color=c, ls="--",
                   label=f"worst of {b['flights']} random flights ({b['wall_s']:.0f} s)")  # fmt: skip
    ax.set_xlabel("flights simulated")
    ax.set_ylabel(f"{margin} [{unit}]" if unit else margin)
    ax.set_title("Worst case: gradient search against random sampling", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def tornado_figure(result: dict, top: int = 20):
    """The ``top`` largest elasticities (mean over the flights, bars; spread, whiskers)."""
    rows = [r for r in result["rows"] if np.isfinite(r["mean"])][:top][::-1]
    fig, ax = plt.subplots(figsize=(7, 0.28 * len(rows) + 1.4))
    y = np.arange(len(rows))
    means = np.asarray([r["mean"] for r in rows])
    ax.barh(y, means, xerr=[r["std"] for r in rows], color=np.where(means > 0, "tab:red", "tab:blue"),
            alpha=0.8, error_kw={"lw": 0.8, "capsize": 2})  # fmt: skip
    ax.set_yticks(y, [r["parameter"] for r in rows], fontsize=8)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel(f"elasticity d log {result['metric']} / d log parameter")
    ax.set_title(f"Sensitivity of {result['metric']} over {result['used']} flights "
                 "(mean, whiskers: spread)", fontsize=9)  # fmt: skip
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return fig


def estimate_figure(curves: dict, event: str, truth: float | None = None):
    """Failure-probability estimates and their 95 % intervals against flights simulated,
    one curve per method (``{label: [(flights, p, lo, hi)]}``)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for (label, rows), c in zip(curves.items(), ("tab:red", "tab:blue", "tab:green"), strict=False):
        n, p, lo, hi = (np.asarray(x, float) for x in zip(*rows, strict=True))
        if len(n) == 1:
            ax.plot(n, p, "o", color=c, label=label)
            continue
        ax.plot(n, p, "-", color=c, label=label)
        ax.fill_between(n, lo, hi, color=c, alpha=0.2)
    if truth is not None:
        ax.axhline(truth, color="k", ls="--", label="reference")
    ax.set_yscale("log")
    ax.set_xlabel("flights simulated")
    ax.set_ylabel(f"P({event})")
    ax.set_title("Failure probability and 95 % interval", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_sweep(result, bins: int = 6) -> dict:
    """A sweep as data (:meth:`quadjax.analysis.sweep.SweepResult.to_pandas`, pandas needed): the
    position rms against each inertia factor coloured by divergence, its quantiles (p5,
    p50, p95) over groups of the pitch inertia factor, and the error envelope over time
    (when recorded)."""
    import pandas as pd

    from quadjax.analysis.sweep import SweepResult

    if not isinstance(result, SweepResult):
        fail("result", type(result).__name__, "a SweepResult (quadjax.run_sweep or load_sweep)")
    check_count("bins", bins, 100)
    df = result.to_pandas()
    df["pos_rms"] = metrics.pos_rms(df)
    figs = {}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5), sharey=True)
    for ax, a in zip(axes, "xyz", strict=True):
        for flag, c, label in ((False, "tab:blue", "healthy"), (True, "tab:red", "diverged")):
            d = df[df.diverged == flag]
            ax.scatter(d[f"inertia_{a}"], d.pos_rms, s=8, color=c, alpha=0.6, label=label)
        ax.set_xlabel(f"inertia factor {a}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("position rms [m]")
    axes[0].legend(fontsize=8)
    axes[1].set_title(f"{len(df)} flights", fontsize=10)
    fig.tight_layout()
    figs["rms_vs_inertia"] = fig
    groups = df[~df.diverged].groupby(pd.cut(df.inertia_y, bins), observed=True).pos_rms
    q = groups.quantile([0.05, 0.5, 0.95]).unstack()
    mid = [iv.mid for iv in q.index]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.fill_between(mid, q[0.05], q[0.95], alpha=0.3, label="p5-p95")
    ax.plot(mid, q[0.5], "o-", label="median")
    figs["quantiles_by_iy"] = _finish(fig, ax, "inertia factor y (group centre)",
                                      "position rms [m]", "Healthy flights by pitch inertia")  # fmt: skip
    if result.envelope is not None and len(result.envelope["pos_err"]):
        figs["envelope"] = sweep_figures(result.table, result.columns, result.envelope)["envelope"]
    return figs
