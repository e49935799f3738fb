"""Rerun the tables of docs/results.md, or some of them, and rewrite them in place.

    python benchmarks/make_results.py                 # every table: hours on 2 cores
    python benchmarks/make_results.py battery sweeps  # a named subset
    python benchmarks/make_results.py --render        # rewrite from the stored results
    python benchmarks/make_results.py --list          # the tables, with their commands

Each table of docs/results.md sits between ``<!-- table:NAME -->`` and
``<!-- /table:NAME -->``. A table is made of its results files under benchmarks/results/
(written by the commands it lists) by a renderer here, and is followed by one line saying
which commit, machine, JAX version and dtype they came from. That line comes from
``benchmarks/results/stamps.json``, which this script writes when it reruns a table (the
commit is the working tree's, marked ``+dirty`` when it has changes); a results file that
it has not rerun keeps the stamp of the commit that last wrote it. So every number in the
docs is either this commit's or marked with the commit it came from.

``tests/test_results_docs.py`` renders every table from the stored files and checks that
docs/results.md shows exactly that: the docs cannot drift from the results.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import platform
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
DOC = ROOT / "docs" / "results.md"
STAMPS = RESULTS / "stamps.json"


@dataclasses.dataclass(frozen=True)
class Table:
    """One table of docs/results.md: the commands that remake its results files (run from
    the repository's root), the files, and the renderer from them to markdown rows."""

    commands: tuple
    files: tuple
    render: Callable[[], list]


def _json(name: str):
    return json.loads((RESULTS / name).read_text())


def _range(r, digits=1) -> str:
    return f"{r[0]:.{digits}f}..{r[1]:.{digits}f}"


# -- renderers ------------------------------------------------------------------------


def _paper() -> list:
    d = _json("paper_figures.json")
    s1, s2, s3 = d["scenario1_virtual"], d["scenario2_virtual"], d["scenario3_virtual"]
    s3t, low = d["scenario3_thrust"], d["scenario2_gust_scale_0.15"]
    cm = lambda s: " / ".join(f"{x:g}" for x in s["max_err_after_10s_cm"])  # noqa: E731
    g = lambda v: " / ".join(f"{x:.2g}" for x in v)  # noqa: E731
    m = lambda v, k=1: f"{v[0]:.{k}f}..{v[1]:.{k}f}"  # noqa: E731
    rows = [
        ("5 (sc. 1 position)", 'circle tracked, error "null" after the transient',
         f"x {m(s1['x_range_m'])} m, y {m(s1['y_range_m'])} m, z {m(s1['z_range_m'])} m; max "
         f"error x / y / z {cm(s1)} cm",
         "the z channel keeps about 1.2 cm of offset: the sigma-modification leak "
         "(1/sigma1 = 100 s)"),
        ("6 (sc. 1 attitude)", "roll and pitch within -10..+10 deg, yaw +-25 deg (0.43 rad)",
         f"roll {m(s1['roll_range_deg'])} deg, pitch {m(s1['pitch_range_deg'])} deg, yaw "
         f"{m(s1['yaw_range_deg'])} deg", ""),
        ("7 (sc. 1 forces)", "smooth, within 0..4 N", f"{m(s1['force_range_n'], 2)} N",
         "one rotor touches 0 N for an instant at the start (observer initial error of 1 m "
         "in z)"),
        ("8 (sc. 1 3-D)", "the circle", "the circle (`path3d.png`)", ""),
        ("9 (sc. 1 battery)", "current on a -2..6 A axis; voltage 22.6 -> 21.8 V; SOC 100 -> "
         "99.4 %", f"current {m(s1['current_range_a'], 3)} A; voltage "
         f"{s1['voltage_start_end_v'][0]:.1f} -> {s1['voltage_start_end_v'][1]:.1f} V; SOC 100 "
         f"-> {s1['soc_end_pct']:g} %",
         "known: a 21.6 V (6S) pack with standard Li-ion points is near 25 V when full; the "
         "plotted level cannot come from standard parameters (docs/modelling.md §5), we "
         "match the physics"),
        ("10 (gusts)", "+-0.2..0.3 m/s on each axis",
         f"std {g(s2['gust_std_mps'])} m/s, peaks {g(s2['gust_max_abs_mps'])} m/s (x / y / z, "
         "seed 0)", "known: the paper's own sigma (0.68 / 0.68 / 0.34 m/s) predicts 5-8 "
         "times the plotted gust; `WindParams(scale=0.15)` reproduces the figure (peaks "
         f"{g(low['gust_max_abs_mps'])} m/s)"),
        ("11 (sc. 2 position)", "tracking holds under the gust",
         f"max error x / y / z {' / '.join(f'{x:.0f}' for x in s2['max_err_after_10s_cm'])} "
         "cm (seed 0)", f"with the full-sigma gust; at scale 0.15: {cm(low)} cm"),
        ("12 (sc. 2 attitude)", "gust visible in roll and pitch; pitch axis -5..10 deg",
         f"roll {m(s2['roll_range_deg'])} deg, pitch {m(s2['pitch_range_deg'])} deg",
         f"the larger gust (scale 0.15: roll {m(low['roll_range_deg'])} deg, pitch "
         f"{m(low['pitch_range_deg'])} deg)"),
        ("13 (sc. 2 forces)", "within 0..4 N, gust visible", f"{m(s2['force_range_n'], 2)} N",
         ""),
        ("14 (sc. 2 3-D)", "circle with gust wobble", "same", ""),
        ("15 (sc. 3 position)", "x and y within about -1..1 m, z 1 -> 5 m",
         f"x {m(s3['x_range_m'], 2)} m, y {m(s3['y_range_m'], 2)} m, z "
         f"{m(s3['z_range_m'], 2)} m; max error {cm(s3)} cm",
         "plant inertia +40 %, controller and observer nominal"),
        ("16 (sc. 3 attitude)", "roll on a -20..+10 deg axis, pitch within about +-10 deg, "
         "yaw to pi/3", f"roll {m(s3['roll_range_deg'])} deg, pitch "
         f"{m(s3['pitch_range_deg'])} deg, yaw {m(s3['yaw_range_deg'], 0)} deg",
         f"yaw overshoots pi/3 = 60 deg by {s3['yaw_range_deg'][1] - 60:.0f} deg in the "
         "transient. With `observer_xy=\"thrust\"` pitch reaches "
         f"{s3t['pitch_range_deg'][0]:.0f} deg: that reading, not the paper, pitches "
         f"scenario 3 to {abs(s3t['pitch_range_deg'][0]):.0f} deg"),
        ("17 (sc. 3 forces)", "within 0..4 N", f"{m(s3['force_range_n'], 2)} N", ""),
        ("18 (sc. 3 3-D)", "the spiral", "the spiral", ""),
    ]  # fmt: skip
    return ["| Fig | paper | quadjax | note |", "|---|---|---|---|",
            *(f"| {a} | {b} | {c} | {n} |" for a, b, c, n in rows)]  # fmt: skip


PRESETS = (("paper", 1.55), ("lipo_4s_5000", 5.0), ("panasonic_cgr18650da", 2.33))


def _battery_json():
    """The 1C discharges of every preset by both extractions (benchmarks/results/battery.json)."""
    from quadjax.models import battery_presets, discharge

    rows = []
    for name, amps in PRESETS:
        for ext in ("matlab", "zero_current"):
            r = discharge.discharge_to_cutoff(battery_presets.PRESETS[name], current=amps,
                                              extraction=ext, dt=1.0, max_hours=3.0)  # fmt: skip
            rows.append({"preset": name, "current_a": amps, "extraction": ext,
                         "time_to_cutoff_s": r["time_to_cutoff_s"],
                         "energy_wh": r["energy_wh"]})  # fmt: skip
    out = {"rows": rows, **_machine()}
    (RESULTS / "battery.json").write_text(json.dumps(out, indent=1) + "\n")


def _battery() -> list:
    rows = {(r["preset"], r["extraction"]): r for r in _json("battery.json")["rows"]}
    out = ["| preset | time to cut-off, matlab | zero_current | energy delivered (matlab) |",
           "|---|---|---|---|"]  # fmt: skip
    for name, amps in PRESETS:
        a, b = rows[name, "matlab"], rows[name, "zero_current"]
        out.append(f"| `{name}` ({amps:g} A) | {a['time_to_cutoff_s'] / 60:.2f} min "
                   f"({a['time_to_cutoff_s']:.0f} s) | {b['time_to_cutoff_s'] / 60:.2f} min | "
                   f"{a['energy_wh']:.2f} Wh |")  # fmt: skip
    return out


def _sweep_stats(folder: Path) -> dict:
    import numpy as np

    import quadjax
    from quadjax.loop import metrics

    r = quadjax.load_sweep(folder)
    m = r.metrics  # the table's columns as Metrics
    df = {n: np.asarray(getattr(m, n)) for n in metrics.NAMES}
    div = df["diverged"] > 0.5
    rms = np.asarray(metrics.pos_rms(m))  # NaN for a diverged flight: its errors are undefined
    tilt = np.asarray(metrics.max_tilt(m))
    ok = ~div
    q = lambda x, p: float(np.percentile(x, p))  # noqa: E731
    return {"n": len(div), "diverged": int(div.sum()),
            "rms": [q(rms[ok], 50), q(rms[ok], 95), float(rms[ok].max())],
            "err": [q(df["max_pos_err"][ok], p) for p in (50, 95)]
            + [float(df["max_pos_err"][ok].max())],
            "tilt": [q(tilt[ok], 95), float(tilt[ok].max())],
            "energy": float(df["energy_j"][ok].mean())}  # fmt: skip


SWEEPS = ("virtual", "thrust")


def _sweeps() -> list:
    s = {k: _sweep_stats(RESULTS / "sweeps" / k) for k in SWEEPS}
    f = lambda v, d=2: " / ".join(f"{x:.{d}f}" for x in v)  # noqa: E731
    v, t = s["virtual"], s["thrust"]
    return [
        f"| scenario 2, {v['n']} flights, spread 0.4, 60 s | `virtual` (default, the paper's "
        "Eq 37) | `thrust` |",
        "|---|---|---|",
        f"| diverged (flipped) | **{v['diverged']}** | **{t['diverged']}** |",
        f"| position rms, p50 / p95 / max (healthy) | {f(v['rms'], 3)} m | {f(t['rms'], 3)} m |",
        f"| max position error after 10 s, p50 / p95 / max (healthy) | {f(v['err'])} m | "
        f"{f(t['err'])} m |",
        f"| max tilt (roll or pitch), p95 / max (healthy) | {f(v['tilt'], 1)} deg | "
        f"{f(t['tilt'], 1)} deg |",
        f"| rotor energy, mean (healthy) | {v['energy']:.0f} J | {t['energy']:.0f} J |",
    ]


def _controllers() -> list:
    with open(RESULTS / "compare" / "compare.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    by = {(r["controller"], r["gains"], r["scenario"]): r for r in rows}
    out = ["| controller | gains | scenario 2: diverged | position rms p50 / p95 / max [m] | "
           "max error p95 [m] | max tilt [deg] | energy [J] | scenario 3: position rms [m] "
           "| max tilt [deg] |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for gains in ("default", "tuned"):
        for c in ("afbc", "backstepping", "pid", "geometric"):
            if (c, gains, "2") not in by:
                continue
            a, b = by[c, gains, "2"], by[c, gains, "3"]
            three = (f"**flips** ({float(b['max_tilt_deg']):.1f} deg) | -" if int(b["diverged"])
                     else f"{float(b['pos_rms_p50']):.3f} | {float(b['max_tilt_deg']):.1f}")  # fmt: skip
            out.append(f"| {c} | {gains} | {a['diverged']} / {a['flights']} | "
                       f"{float(a['pos_rms_p50']):.3f} / {float(a['pos_rms_p95']):.3f} / "
                       f"{float(a['pos_rms_max']):.3f} | {float(a['max_pos_err_p95']):.2f} | "
                       f"{float(a['max_tilt_deg']):.1f} | {float(a['energy_j_mean']):.1f} | "
                       f"{three} |")  # fmt: skip
    return out


def _tune_batch() -> list:
    d = _json("tune_batch.json")
    best = {b["gains"]: b for b in d["best"]}
    out = ["| at the gains | B_noise [flights] | B* [flights], 90 % interval |", "|---|---:|---:|"]
    for n in d["noise"]:
        b = best[n["gains"]]
        out.append(f"| {n['gains']} | {n['b_noise']:.1f} ({n['interval'][0]:.1f}-"
                   f"{n['interval'][1]:.1f}) | {b['best_batch']:.0f} ({b['interval'][0]:.0f}-"
                   f"{b['interval'][1]:.0f}) |")  # fmt: skip
    return out


def _realism_row(label, trained, ev: dict) -> str:
    cells = " | ".join(f"{ev[k]['mean']:.3f} / {ev[k]['worst_decile']:.3f}"
                       for k in ("off", "cited", "harsh"))  # fmt: skip
    div = " / ".join(str(ev[k]["diverged"]) for k in ("off", "cited", "harsh"))
    return f"| {label} | {trained} | {cells} | {div} | {ev['off']['energy_j']:.1f} |"


def _tuning() -> list:
    d = _json("tuning_report.json")
    out = ["| gains | trained at | off | cited | harsh | diverged off / cited / harsh | "
           "energy off [J] |", "|---|---|---|---|---|---|---|",
           _realism_row("paper", "-", d["paper"])]  # fmt: skip
    for r in d["runs"]:
        out.append(_realism_row(r["label"], r["realism"], r["held_out"]))
    return out


def _across_row(label: str, a: dict) -> str:
    one = lambda s: f"{s['pos_rms']:.4f} ({s['max_tilt_deg']:.1f})"  # noqa: E731
    two = a["scenario2"]
    return (f"| {label} | {one(a['scenario1'])} | {two['mean']:.3f} / {two['worst_decile']:.3f}, "
            f"{two['diverged']} diverged | {one(a['scenario3'])} |")  # fmt: skip


#: The tuning report's runs shown across the scenarios (the rest are in its JSON).
ACROSS = ("adam mean", "adam cvar0.2", "adam mean harsh", "cmaes mean", "adam mean sc2,3")


def _across() -> list:
    d = _json("tuning_report.json")
    out = ["| gains | scenario 1 | scenario 2 (1000 x 60 s) | scenario 3 |", "|---|---|---|---|",
           _across_row("paper", d["across_paper"])]  # fmt: skip
    for r in (r for r in d["runs"] if r["label"] in ACROSS):
        trained = f", trained at {r['realism']}" if r["realism"] != "off" else ""
        scen = ",".join(map(str, r["scenarios"]))
        out.append(_across_row(f"{r['label']}, tuned on {scen}{trained}", r["across"]))
    return out


def _performance() -> list:
    d = _json("throughput_full.json")
    run = d["runs"]["float32"]
    c = d["c_loop"]["mean_traj_steps_per_s"]
    e2e, grad = d["end_to_end"], run["gradient"]
    out = ["| what | quadjax | against the C loop |", "|---|---|---|"]
    for g in d["goal"]:  # as the sweep command runs them
        out.append(f"| scenario {g['scenario']}, {g['batch']} flights of {g['duration']:g} s, "
                   f"both cores, as the sweep command runs it | {g['traj_steps_per_s'] / 1e6:.1f} "
                   f"M steps/s | {g['traj_steps_per_s'] / c:.2f}x its steps/s |")  # fmt: skip
    out.append(
        f"| the README's sweep (`{e2e['command']}`, start-up and figures included) | "
        f"{e2e['wall_s']:.1f} s | {e2e['vs_c_loop_time']:.2f} of its time |"
    )
    out.append(
        f"| the same, run again with the compiled flight cached | "
        f"{e2e['warm_wall_s']:.1f} s | {e2e['vs_c_loop_time_warm']:.2f} |"
    )
    out.append(f"| a tuning step, {grad['batch']} flights of {grad['duration']:g} s | "
               f"{grad['tune_step_s']:.2f} s | {grad['gradient_vs_forward']:.1f}x a forward "
               "sweep of the same flights |")  # fmt: skip
    out.append(
        f"| the tuning command's first step (traced and compiled beside the validation) "
        f"| {grad['tune_first_step_s']:.1f} s after {grad['tune_traced_s']:.1f} s | |"
    )
    out.append(f"| the tuning command (`{grad['command']}`) from an empty cache, start-up "
               f"included | {grad['command_wall_s']:.1f} s | |")  # fmt: skip
    if "short_flights" in d:
        sf, wc = d["short_flights"], d["worst_case"]
        out.append(f"| many short flights (`{sf['command']}`, start-up and report included; "
                   f"{sf['peak_rss_bytes'] / 2**30:.2f} GiB peak, "
                   f"{sf['bytes_written'] / 2**20:.0f} MiB in {sf['files']} files) | "
                   f"{sf['wall_s']:.0f} s, {sf['traj_steps_per_s'] / 1e6:.1f} M steps/s | "
                   f"{sf['traj_steps_per_s'] / c:.2f}x its steps/s; {sf['vs_long_sweep']:.2f} of "
                   "the 4096 x 10 s sweep's rate |")  # fmt: skip
        out.append(f"| a worst-case search's steady cost per added budget flight (`{wc['command']}`"
                   f", budgets {wc['budgets'][0]} and {wc['budgets'][1]}) | "
                   f"{wc['s_per_budget_flight'] * 1e3:.1f} ms | {wc['vs_sweep_flight']:.1f}x a "
                   "flight of the 4096 x 10 s sweep |")  # fmt: skip
    return out


def _ci(f: dict) -> str:
    if f["p"] is None:
        return f"none seen in {f['flights']} flights ({f['method']})"
    hi = "-" if f["ci_high"] is None else f"{f['ci_high']:.2g}"
    lo = "-" if f["ci_low"] is None else f"{f['ci_low']:.2g}"
    return f"{f['p']:.2g} [{lo}, {hi}]"


def _vehicles() -> list:
    d = _json("vehicles.json")
    out = ["| vehicle | gains | held-out: lost | mean / p95 position rms [m] | P(diverged), 95 % "
           "interval |", "|---|---|---|---|---|"]  # fmt: skip
    for r in d["rows"]:
        for label, x in r["sets"].items():
            h = x["held_out"]
            out.append(f"| `{r['vehicle']}` | {label} | {h['diverged']} / {h['flights']} | "
                       f"{h['pos_rms_mean']:.3f} / {h['pos_rms_p95']:.3f} | {_ci(x['failure'])} |")  # fmt: skip
    return out


TUNED = " && ".join(
    f"quadjax tune --controller {c} --scenario 2 --steps 30 --batch 16 --duration 10 "
    f"--out benchmarks/results/tuned/{c} --force"
    for c in ("afbc", "backstepping", "pid", "geometric")
)
TABLES = {
    "paper": Table(("python benchmarks/paper_figures.py",), ("paper_figures.json",), _paper),
    "battery": Table(
        ("python benchmarks/make_results.py --battery-json",), ("battery.json",), _battery
    ),  # fmt: skip
    "sweeps": Table(
        tuple(
            f"quadjax sweep --scenario 2 --seeds 1000 --inertia-spread 0.4 --duration 60 "
            f"--observer-xy {k} --out benchmarks/results/sweeps/{k} --force"
            for k in SWEEPS
        ),
        tuple(f"sweeps/{k}/table.npz" for k in SWEEPS),
        _sweeps,
    ),
    "controllers": Table(
        (
            TUNED,
            "quadjax compare --seeds 1000 --tuned-dir "
            "benchmarks/results/tuned --out benchmarks/results/compare --force",
        ),
        ("compare/compare.csv",),
        _controllers,
    ),  # fmt: skip
    "tune-batch": Table(("python benchmarks/tune_batch.py",), ("tune_batch.json",), _tune_batch),
    "tuning": Table(("python benchmarks/tuning_report.py",), ("tuning_report.json",), _tuning),
    "tuning-across": Table(
        ("python benchmarks/tuning_report.py",), ("tuning_report.json",), _across
    ),  # fmt: skip
    "vehicles": Table(("python benchmarks/vehicles.py",), ("vehicles.json",), _vehicles),
    "performance": Table(
        ("python benchmarks/throughput.py",), ("throughput_full.json",), _performance
    ),  # fmt: skip
}


# -- stamps and the document ------------------------------------------------------------


def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()  # fmt: skip


def _machine() -> dict:
    import jax
    import jax.numpy as jnp

    return {"machine": platform.processor() or platform.machine(), "jax": jax.__version__,
            "dtype": str(jnp.result_type(float)), "cores": len(jax.devices())}  # fmt: skip


def stamp_of(name: str) -> dict:
    """Where table ``name``'s numbers came from: the stamp its last rerun wrote, or the
    commit that last changed its results files."""
    stamps = json.loads(STAMPS.read_text()) if STAMPS.exists() else {}
    if name in stamps:
        return stamps[name]
    paths = [str(RESULTS.relative_to(ROOT) / f) for f in TABLES[name].files]
    commit = _git("log", "-1", "--format=%h", "--", *paths) or "uncommitted"
    return {"commit": commit, "machine": "the 2-core x86_64 machine of docs/results.md"}


def _stamp_line(name: str) -> str:
    s = stamp_of(name)
    cmds = "; ".join(f"`{c}`" for c in TABLES[name].commands)
    labels = {"machine": "{}", "jax": "JAX {}", "dtype": "{}"}
    where = ", ".join(label.format(s[k]) for k, label in labels.items() if k in s)
    return f"*Measured at commit {s['commit']} ({where}) by {cmds}.*"


def block(name: str) -> str:
    return "\n".join([*TABLES[name].render(), "", _stamp_line(name)])


def rewrite(text: str, names) -> str:
    """``text`` with the blocks of ``names`` rendered anew."""
    for name in names:
        pat = re.compile(rf"(<!-- table:{re.escape(name)} -->\n).*?(\n<!-- /table:"
                         rf"{re.escape(name)} -->)", re.S)  # fmt: skip
        if not pat.search(text):
            sys.exit(f"make_results: docs/results.md has no block <!-- table:{name} -->")
        text = pat.sub(lambda m: m.group(1) + block(name) + m.group(2), text)
    return text


def rerun(name: str):
    for cmd in TABLES[name].commands:
        print(f"make_results: {name}: {cmd}", flush=True)
        subprocess.run(cmd, shell=True, cwd=ROOT, check=True)
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no", "--", "quadjax"))
    stamps = json.loads(STAMPS.read_text()) if STAMPS.exists() else {}
    stamps[name] = {"commit": _git("rev-parse", "--short", "HEAD") + ("+dirty" if dirty else ""),
                    "date": datetime.date.today().isoformat(), **_machine()}  # fmt: skip
    STAMPS.write_text(json.dumps(stamps, indent=1, sort_keys=True) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help=f"tables to rerun (default all: {', '.join(TABLES)})")
    ap.add_argument("--render", action="store_true", help="rewrite from the stored results only")
    ap.add_argument("--list", action="store_true", help="list the tables and their commands")
    ap.add_argument("--battery-json", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.battery_json:
        return _battery_json()
    unknown = [n for n in a.names if n not in TABLES]
    if unknown:
        ap.error(f"unknown table {unknown[0]!r}: expected any of {', '.join(TABLES)}")
    names = a.names or list(TABLES)
    if a.list:
        for n in names:
            print(f"{n}:\n  " + "\n  ".join(TABLES[n].commands))
        return None
    if not a.render:
        for n in names:
            rerun(n)
    DOC.write_text(rewrite(DOC.read_text(), names))
    print(f"make_results: rewrote {', '.join(names)} in {DOC.relative_to(ROOT)}")
    return None


if __name__ == "__main__":
    main()
