"""Command line: ``quadjax simulate | sweep | tune | battery``.

Bad input is reported as one line on stderr with exit status 2, before anything is
compiled; results are written atomically and never into a folder that already holds
results unless ``--force``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from quadjax.battery import PRESETS
from quadjax.params import ObserverXY
from quadjax.scenarios import get_scenario


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _expose_cpu_cores():
    """On CPU, expose every core as a JAX device unless the user configured XLA already.

    Must run before JAX creates its backend (the first computation)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and not os.environ.get("JAX_PLATFORMS"):
        n = os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def _common(p, duration_default_help="the scenario's"):
    p.add_argument("--scenario", type=int, required=True, help="paper scenario: 1, 2 or 3")
    p.add_argument(
        "--duration", type=float, default=None, help=f"flight length [s] ({duration_default_help})"
    )
    p.add_argument("--gains", default=None, help="JSON file with any subset of the gain arrays")
    p.add_argument(
        "--observer-xy", choices=("virtual", "thrust"), default="virtual",
        help="observer x/y channels: virtual (the paper's Eq 37, u5/u6; default) or thrust "
        "(the thrust expression at the estimated attitude)",
    )  # fmt: skip
    p.add_argument(
        "--battery", default=None, metavar="PRESET|FILE",
        help=f"pack: a preset ({', '.join(PRESETS)}; default paper) or a datasheet JSON file",
    )  # fmt: skip
    _extraction(p)
    p.add_argument(
        "--voltage-sag", action="store_true",
        help="rotor-force limit scales with (V / V_full)^2 (off by default)",
    )  # fmt: skip
    p.add_argument("--out", default=None, help="output folder")
    p.add_argument("--force", action="store_true", help="overwrite results already in --out")


def _extraction(p):
    p.add_argument(
        "--battery-extraction", choices=("matlab", "zero_current"), default="matlab",
        help="E0, K from the datasheet: matlab (Tremblay-Dessaint 2009, default) or zero_current",
    )  # fmt: skip


def _build(a, **extra):
    """The scenario of the common flags (gains, observer form, battery, sag)."""
    from quadjax import api, io

    gains = io.load_gains(a.gains) if a.gains else None
    params = None
    if a.battery is not None:
        base = get_scenario(a.scenario).params  # validates the scenario number
        params = base._replace(battery=io.battery_preset_or_file(a.battery))
    return api.build(
        a.scenario, duration=a.duration, gains=gains, params=params,
        observer_xy=a.observer_xy, battery_extraction=a.battery_extraction,
        voltage_sag=a.voltage_sag, **extra,
    )  # fmt: skip


def _parser():
    top = _Parser(prog="quadjax", description=__doc__.splitlines()[0])
    sub = top.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("simulate", help="one flight: trajectory.npz, figures, summary")
    _common(s)
    s.add_argument("--dt", type=float, default=None, help="step [s] (1e-3)")
    s.add_argument("--seed", type=int, default=0, help="gust seed (scenario 2)")
    s.add_argument("--integrator", choices=("euler", "rk4"), default=None)
    s.add_argument(
        "--until-empty", action="store_true",
        help="also fly the reference repeatedly until the battery cut-off and report the flight time",
    )  # fmt: skip
    w = sub.add_parser(
        "sweep", help="Monte-Carlo robustness sweep: metrics.csv, summary.json, figures"
    )
    _common(w)
    w.add_argument("--seeds", type=int, required=True, help="number of trajectories")
    w.add_argument(
        "--inertia-spread", type=float, required=True, help="F: inertia factors in [1-F, 1+F]"
    )
    w.add_argument("--mass-spread", type=float, default=0.0, help="mass factors in [1-F, 1+F] (0)")
    w.add_argument("--seed", type=int, default=0, help="base seed (0)")
    w.add_argument(
        "--chunk", type=int, default=None, help="trajectories per compiled batch (from memory)"
    )
    w.add_argument(
        "--envelope",
        type=int,
        default=32,
        help="record the first K trajectories for the envelope plot (32)",
    )
    w.add_argument("--resume", action="store_true", help="reuse the finished chunks in --out")
    t = sub.add_parser(
        "tune", help="tune gains by gradient descent: gains.json, history.csv, loss.png"
    )
    _common(t)
    t.add_argument("--steps", type=int, required=True, help="optimisation steps")
    t.add_argument("--batch", type=int, required=True, help="gust seeds and inertia draws per step")
    t.add_argument("--seed", type=int, default=0, help="base seed (0)")
    t.add_argument("--tune", default="c1,c2,gamma", help="comma-separated gain names (c1,c2,gamma)")
    t.add_argument(
        "--lr", type=float, default=0.05, help="adam learning rate on the log-gains (0.05)"
    )
    t.add_argument(
        "--inertia-spread", type=float, default=0.4, help="inertia factors in [1-F, 1+F] (0.4)"
    )
    t.add_argument(
        "--cvar",
        type=float,
        default=None,
        help="minimise the mean of the worst fraction instead of the mean",
    )
    t.add_argument("--val-every", type=int, default=5, help="validate every K steps (5)")
    t.add_argument("--val-count", type=int, default=64, help="validation trajectories (64)")
    b = sub.add_parser(
        "battery", help="discharge the pack alone at constant current or power to its cut-off"
    )
    src = b.add_mutually_exclusive_group()
    src.add_argument("--preset", choices=tuple(PRESETS), default=None, help="a named pack (paper)")
    src.add_argument("--params", default=None, metavar="FILE", help="a datasheet JSON file")
    load = b.add_mutually_exclusive_group(required=True)
    load.add_argument("--current", type=float, default=None, help="constant current [A]")
    load.add_argument("--power", type=float, default=None, help="constant rotor power [W]")
    _extraction(b)
    b.add_argument("--dt", type=float, default=1.0, help="step [s] (1)")
    b.add_argument("--max-hours", type=float, default=48.0, help="give up after this (48)")
    b.add_argument("--out", default=None, help="write discharge.csv, summary.json, discharge.png")
    b.add_argument("--force", action="store_true", help="overwrite results already in --out")
    return top


def cmd_battery(a) -> int:
    from quadjax import battery, io, plotting
    from quadjax.validation import check_range

    bp = io.load_battery(a.params) if a.params else PRESETS[a.preset or "paper"]
    name = a.params or a.preset or "paper"
    check_range("dt", a.dt, 1e-3, 60.0, hi_open=False)
    check_range("max-hours", a.max_hours, 0.0, 1000.0, lo_open=True, hi_open=False)
    if a.current is not None:
        check_range("current", a.current, 0.0, 1e4, lo_open=True)
    else:
        check_range("power", a.power, 0.0, 1e6, lo_open=True)
    out = io.prepare_out(a.out, "", a.force) if a.out else None
    r = battery.discharge_to_cutoff(
        bp, current=a.current, power=a.power, extraction=a.battery_extraction, dt=a.dt,
        max_hours=a.max_hours,
    )  # fmt: skip
    load = f"{a.current:g} A" if a.current is not None else f"{a.power:g} W"
    t_cut = r["time_to_cutoff_s"]
    print(f"quadjax battery: {name}, {int(bp.series)}S{int(bp.parallel)}P, constant {load}, "
          f"{a.battery_extraction} extraction")  # fmt: skip
    if t_cut is None:
        print(f"  no cut-off within {a.max_hours:g} h; {r['energy_wh']:.3f} Wh delivered")
    else:
        print(f"  time to cut-off ({r['v_cutoff']:g} V): {t_cut:.1f} s ({t_cut / 60:.2f} min), "
              f"energy delivered {r['energy_wh']:.3f} Wh")  # fmt: skip
    if out is not None:
        rows = [[f"{x:.6f}" for x in row] for row in
                zip(r["t"], r["voltage"], r["soc"], r["current"], strict=True)]  # fmt: skip
        io.write_csv(out / "discharge.csv", ["t", "voltage", "soc", "current"], rows)
        io.save_figure(plotting.discharge_figure(r, f"{name}, {load}:"), out / "discharge.png")
        io.write_json(out / "summary.json", {
            "battery": name, "datasheet": dict(zip(battery.DATASHEET_FIELDS,
                                                   (float(getattr(bp, f)) for f in battery.DATASHEET_FIELDS), strict=True)),
            "extraction": a.battery_extraction, "current_a": a.current, "power_w": a.power,
            "dt_s": a.dt, "time_to_cutoff_s": t_cut, "reached_cutoff": r["reached_cutoff"],
            "energy_wh": r["energy_wh"], "model": r["model"],
        })  # fmt: skip
        print(f"  wrote {out}/discharge.csv, summary.json and discharge.png")
    return 0


def cmd_tune(a) -> int:
    from quadjax import io
    from quadjax import tune as tuning

    sc = _build(a)
    names = tuple(n.strip() for n in a.tune.split(",") if n.strip())
    out = io.prepare_out(a.out, f"runs/tune{a.scenario}", a.force)
    print(f"quadjax tune: scenario {a.scenario}, {a.steps} steps of {a.batch} flights of "
          f"{sc.config.duration:g} s, tuning {', '.join(names)} -> {out}")  # fmt: skip
    result = tuning.tune(sc, a.steps, a.batch, a.seed, names, a.lr, a.inertia_spread, a.cvar,
                         a.val_every, a.val_count, progress=True)  # fmt: skip
    tuning.write_results(out, result, names, sc)
    first = result.history[0]["val_loss"]
    best = min(r["val_loss"] for r in result.history if r["val_loss"] is not None)
    print(f"  validation score (mean position rms [m]): paper gains {first:.4f}, best {best:.4f} "
          f"at step {result.best_step}")  # fmt: skip
    print(f"  first step (compile) {result.compile_s:.1f} s, then {result.step_s:.2f} s per step")
    for n in names:
        print(f"  {n}: {np.round(getattr(result.gains, n), 4).tolist()}")
    print(f"  wrote {out}/gains.json, history.csv and loss.png")
    return 0


def cmd_sweep(a) -> int:
    from quadjax import io, sweep

    sc = _build(a)
    gains = sc.params.gains if a.gains else None
    from quadjax.validation import check_count, check_range, check_seed

    check_count("seeds", a.seeds)
    check_range("inertia-spread", a.inertia_spread, 0.0, 1.0)
    check_range("mass-spread", a.mass_spread, 0.0, 1.0)
    check_seed(a.seed)
    if a.chunk is not None:
        check_count("chunk", a.chunk)
    if a.resume and a.out is None:
        raise io.ValidationError("--resume needs --out (the folder of the interrupted sweep)")
    out = io.prepare_out(a.out, f"runs/sweep{a.scenario}", a.force or a.resume)
    gains_dict = io.gains_to_dict(gains) if gains is not None else {}
    print(f"quadjax sweep: scenario {a.scenario}, {a.seeds} trajectories, inertia spread "
          f"{a.inertia_spread:g}, {sc.config.duration:g} s -> {out}")  # fmt: skip
    try:
        result = sweep.run_sweep(
            sc, a.seeds, a.inertia_spread, a.mass_spread, a.seed, a.chunk, out, a.resume,
            envelope=a.envelope, progress=True, gains_dict=gains_dict,
        )  # fmt: skip
    except KeyboardInterrupt:
        sys.stderr.write(
            f"\nquadjax sweep: interrupted; finished chunks are saved in {out}/chunks. "
            f"Resume with the same command plus --resume --out {out}\n"
        )
        return 130
    sweep.write_results(out, result)
    s = result["summary"]
    perf = s["performance"]
    rate = perf["traj_steps_per_s"]
    print(f"  {s['count']} trajectories, {s['diverged']} diverged")
    for name in ("rms_x", "rms_y", "rms_z", "max_pos_err", "energy_j"):
        st = s["metrics"].get(name)
        if st:
            print(
                f"  {name:>12}: mean {st['mean']:.4g}  p50 {st['p50']:.4g}  p95 {st['p95']:.4g}  max {st['max']:.4g}"
            )
    if rate:
        print(f"  {rate / 1e6:.2f} M trajectory-steps/s steady state, compile {perf['compile_s']:.1f} s, "
              f"wall {perf['wall_s']:.1f} s on {len(perf['devices'])} device(s)")  # fmt: skip
    print(f"  wrote {out}/metrics.csv, summary.json and figures")
    return 0


def cmd_simulate(a) -> int:
    from quadjax import api, io, plotting
    from quadjax.battery_flight import flight_time

    extra = {"integrator": a.integrator} if a.integrator else {}
    sc = _build(a, dt=a.dt, **extra)
    out = io.prepare_out(a.out, f"runs/scenario{a.scenario}", a.force)
    flight = api.simulate(sc, seed=a.seed)
    arrays = flight.arrays()
    summary = flight.summary()
    if a.until_empty:
        summary.update(flight_time(sc, seed=a.seed))
    io.write_npz(out / "trajectory.npz", **arrays)
    plotting.plot_flight(flight, out)
    io.write_json(
        out / "summary.json",
        {
            "scenario": a.scenario,
            "seed": a.seed,
            "observer_xy": ObserverXY(sc.config.observer_xy).value,
            **summary,
        },
    )
    _print_summary(flight, summary, out)
    return 0


def _print_summary(flight, s, out):
    cfg = flight.scenario.config
    from quadjax.simulate import t_window

    print(f"quadjax: scenario {flight.scenario.number} ({flight.scenario.title}), "
          f"{cfg.duration:g} s at dt = {cfg.dt:g} s, seed {flight.seed}")  # fmt: skip
    print(f"  errors for t >= {t_window(cfg):g} s: rms x/y/z = {100 * s['rms_x_m']:.2f} / "
          f"{100 * s['rms_y_m']:.2f} / {100 * s['rms_z_m']:.2f} cm, max |e| = "
          f"{100 * s['max_err_x_m']:.2f} / {100 * s['max_err_y_m']:.2f} / "
          f"{100 * s['max_err_z_m']:.2f} cm, yaw rms {s['rms_yaw_rad']:.4f} rad")  # fmt: skip
    print(f"  max |roll| {s['max_roll_deg']:.1f} deg, max |pitch| {s['max_pitch_deg']:.1f} deg, "
          f"rotor forces in [{s['force_min_n']:.2f}, {s['force_max_n']:.2f}] N")  # fmt: skip
    print(f"  rotor energy {s['energy_j']:.1f} J, mean power after transient "
          f"{s['mean_power_window_w']:.2f} W, SOC {s['soc_final_pct']:.2f} %, "
          f"V {s['voltage_final_v']:.2f} V{', DIVERGED' if s['diverged'] else ''}")  # fmt: skip
    if "flight_time_s" in s:
        print(f"  flight time to cut-off: {s['flight_time_s'] / 60:.1f} min simulated, "
              f"{s['flight_time_estimate_s'] / 60:.1f} min estimated from the SOC slope")  # fmt: skip
    print(f"  wrote {out}/trajectory.npz, summary.json and figures")


COMMANDS = {"simulate": cmd_simulate, "sweep": cmd_sweep, "tune": cmd_tune, "battery": cmd_battery}


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    if a.command in ("sweep", "tune"):
        _expose_cpu_cores()
    from quadjax.validation import ValidationError

    try:
        return COMMANDS[a.command](a)
    except ValidationError as e:
        sys.stderr.write(f"quadjax {a.command}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"quadjax {a.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
