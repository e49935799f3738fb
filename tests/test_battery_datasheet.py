"""Battery from datasheet values: MATLAB's extraction, presets, pack scaling, the stand-alone
discharge, JSON files, endurance against full flights, voltage sag."""

import json
import math

import jax
import numpy as np
import pytest
from scipy.optimize import brentq

import quadjax
from quadjax._base.validation import ValidationError
from quadjax.app import inputs
from quadjax.app.cli import main
from quadjax.models import battery, battery_presets, discharge
from quadjax.params import BatteryParams


def _matlab_cutoff_time(bp: BatteryParams, current: float) -> float:
    """Independent: MATLAB's documented extraction and the 2009 discharge curve with the
    filtered current settled (i* = I), solved for V = V_cut with brentq, in plain Python."""
    s, p = bp.series, bp.parallel
    vf, ve, qe, vn, qn, q = (
        bp.v_full * s,
        bp.v_exp * s,
        bp.q_exp * p,
        bp.v_nom * s,
        bp.q_nom * p,
        bp.q * p,
    )
    r, it_, vc = bp.r * s / p, bp.i_typ * p, bp.v_cutoff * s
    a, b = vf - ve, 3 / qe
    e0 = vf + r * it_ - a
    k = (e0 - vn - r * it_ + a * math.exp(-b * qn)) * (q - qn) / (q * (qn + it_))

    def v(x):
        return e0 - k * q / (q - x) * (current + x) + a * math.exp(-b * x) - r * current - vc

    return brentq(v, 1e-9, 0.999 * q) / current * 3600


@pytest.mark.parametrize("name", list(battery_presets.PRESETS))
def test_preset_reaches_the_datasheet_points_at_its_typical_current(name):
    bp = battery_presets.PRESETS[name]
    pk = battery.pack(bp)
    r = discharge.discharge_to_cutoff(bp, current=pk.i_typ, dt=1.0)
    assert r["voltage"][0] == pytest.approx(pk.v_full, rel=1e-5)  # V_full at t = 0
    it = r["t"] * pk.i_typ / 3600
    assert np.interp(pk.q_nom, it, r["voltage"]) == pytest.approx(pk.v_nom, rel=1e-4)
    # the exponential point to the model's accuracy (its tail and polarisation there)
    assert np.interp(pk.q_exp, it, r["voltage"]) == pytest.approx(pk.v_exp, rel=0.01)
    assert np.all(np.diff(r["voltage"][1:]) <= 1e-6)


@pytest.mark.parametrize("name,c_rate", [("panasonic_cgr18650da", 1.0), ("paper", 1.0),
                                         ("lipo_4s_5000", 2.0)])  # fmt: skip
def test_constant_current_cutoff_time_is_the_one_matlabs_extraction_predicts(name, c_rate):
    bp = battery_presets.PRESETS[name]
    current = c_rate * bp.q * bp.parallel
    r = discharge.discharge_to_cutoff(bp, current=current, dt=1.0)
    expected = _matlab_cutoff_time(bp, current)
    assert r["time_to_cutoff_s"] == pytest.approx(expected, rel=0.005)


def test_cgr18650da_at_1c_matches_ns3():
    """ns-3's generic battery model test discharges the same preset at 2.33 A (1C) and
    checks the 3.0 V cut-off at 3459 s."""
    r = discharge.discharge_to_cutoff(battery_presets.PRESETS["panasonic_cgr18650da"], current=2.33)
    assert r["time_to_cutoff_s"] == pytest.approx(3459.0, rel=0.01)


def test_pack_of_cells_scales_voltage_capacity_and_resistance():
    """4S3P at three times the cell current: the same discharge, four times the voltage (in
    float64, so that only the physics and not the rounding is compared)."""
    cell = battery_presets.PRESETS["panasonic_cgr18650da"]
    with jax.enable_x64(True):
        one = discharge.discharge_to_cutoff(cell, current=1.0)
        pack = discharge.discharge_to_cutoff(cell._replace(series=4.0, parallel=3.0), current=3.0)
    assert pack["time_to_cutoff_s"] == pytest.approx(one["time_to_cutoff_s"], rel=1e-9)
    np.testing.assert_allclose(pack["voltage"], 4 * one["voltage"], rtol=1e-9)
    assert pack["energy_wh"] == pytest.approx(12 * one["energy_wh"], rel=1e-9)


def test_constant_power_and_constant_current_agree_where_they_should():
    """At constant power the cut-off comes when I = P / (kappa V_cut); a constant-current
    discharge at that final current reaches the cut-off at the same extracted charge (with
    a fast current filter, so that i* = I at both ends). And the recorded current of the
    constant-power run is P / (kappa V) at every step."""
    bp = battery_presets.PRESETS["paper"]._replace(tau=0.2)
    power = 20.0
    cp = discharge.discharge_to_cutoff(bp, power=power, dt=0.1)
    i_end = power / (bp.kappa * cp["v_cutoff"])
    cc = discharge.discharge_to_cutoff(bp, current=i_end, dt=0.1)
    q_cp = np.sum(cp["current"][1:]) * 0.1 / 3600
    q_cc = i_end * cc["time_to_cutoff_s"] / 3600
    assert q_cp == pytest.approx(q_cc, rel=0.01)
    # (the first step draws at the rest voltage, the t = 0 row shows the loaded one)
    v_prev = np.maximum(cp["voltage"][1:-1], cp["v_cutoff"])
    np.testing.assert_allclose(cp["current"][2:], power / (bp.kappa * v_prev), rtol=1e-4)
    # energy: what the pack delivered is the rotor power over kappa, for the whole run
    assert cp["energy_wh"] == pytest.approx(power / bp.kappa * cp["time_to_cutoff_s"] / 3600,
                                            rel=2e-3)  # fmt: skip


def test_battery_json_is_validated_field_by_field(tmp_path):
    d = dict(zip(battery_presets.DATASHEET_FIELDS, [4.2, 3.9, 0.2, 3.7, 4.5, 5.0, 0.003, 2.0, 3.3, 4, 1],
                 strict=True))  # fmt: skip
    path = tmp_path / "cell.json"
    path.write_text(json.dumps(d))
    bp = inputs.load_battery(path)
    assert bp.v_full == 4.2 and bp.series == 4.0
    for bad, needle in [
        ({**d, "capacity": 5.0}, "unknown key 'capacity'"),
        ({k: v for k, v in d.items() if k != "r"}, "missing r"),
        ({**d, "v_exp": 4.3}, "v_full > v_exp > v_nom > v_cutoff"),
        ({**d, "q_nom": 6.0}, "q > q_nom > q_exp"),
        ({**d, "series": 2.5}, "whole number of cells"),
        ({**d, "r": -1.0}, "r = -1.0"),
        ({**d, "i_typ": "two"}, "i_typ = 'two'"),
    ]:
        path.write_text(json.dumps(bad))
        with pytest.raises(ValidationError, match="battery file") as e:
            inputs.load_battery(path)
        assert needle in str(e.value) and "--" not in str(e.value), str(e.value)


def test_cli_battery_writes_the_contract(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["battery", "--preset", "panasonic_cgr18650da", "--current", "2.33",
                 "--out", str(out)]) == 0  # fmt: skip
    s = json.loads((out / "summary.json").read_text())
    assert s["time_to_cutoff_s"] == pytest.approx(3459.0, rel=0.01) and s["energy_wh"] > 0
    header = (out / "discharge.csv").read_text().splitlines()[0]
    assert header == "t,voltage,soc,current" and (out / "discharge.png").exists()
    assert "time to cut-off" in capsys.readouterr().out
    assert main(["battery", "--power", "-3"]) == 2
    assert main(["battery", "--params", str(tmp_path / "nope.json"), "--current", "1"]) == 2


def test_endurance_agrees_with_a_flight_to_the_cutoff():
    """endurance_min (the battery alone at the flight's mean power after the transient)
    against flying the closed circle of scenario 1 until the cut-off, on a small pack."""
    q = 0.08
    small = BatteryParams(q=q, q_nom=0.904 * q, q_exp=0.049 * q, i_typ=q / 2.3)
    sc = quadjax.build(1, params=quadjax.get_scenario(1).params._replace(battery=small))
    flight = quadjax.simulate(sc, record_every=0)
    out = quadjax.flight_time(sc)
    assert out["battery_reached_cutoff"] and not out["flight_diverged"]
    assert float(flight.metrics.endurance_min) * 60 == pytest.approx(out["flight_time_s"],
                                                                     rel=0.02)  # fmt: skip


def _numpy_time_to_cutoff(bp: BatteryParams, power: float, dt: float) -> float:
    """An independent NumPy discharge of the pack at constant rotor power (explicit Euler
    of the charge and the current filter, the current from the last voltage)."""
    s, p = bp.series, bp.parallel
    q, r, v_cut = bp.q * p, bp.r * s / p, bp.v_cutoff * s
    a, b = (bp.v_full - bp.v_exp) * s, 3.0 / (bp.q_exp * p)
    e0 = bp.v_full * s + r * bp.i_typ * p - a  # MATLAB's extraction, as the module's docs
    k = ((e0 - bp.v_nom * s - r * bp.i_typ * p + a * math.exp(-b * bp.q_nom * p))
         * (q - bp.q_nom * p) / (q * (bp.q_nom * p + bp.i_typ * p)))  # fmt: skip
    it, i_f, t = (1 - bp.soc0 / 100) * q, 0.0, 0.0
    v = e0 - k * q / (q - it) * it + a * math.exp(-b * it)
    while v > v_cut and it < 0.999 * q:
        i = power / (bp.kappa * v)
        it, i_f, t = it + i * dt / 3600, i_f + dt / bp.tau * (i - i_f), t + dt
        h = k * q / (q - min(it, 0.999 * q))
        v = e0 - h * i_f - h * it + a * math.exp(-b * it) - r * i
    return t


SMALL_PACK = BatteryParams(q=0.08, q_nom=0.904 * 0.08, q_exp=0.049 * 0.08, i_typ=0.08 / 2.3)


@pytest.mark.parametrize("pack, watts", [(BatteryParams(), 5.0), (BatteryParams(), 50.0),
                                         (BatteryParams(), 150.0), (SMALL_PACK, 8.0)])  # fmt: skip
def test_endurance_is_the_time_to_the_cutoff_of_an_independent_discharge(pack, watts):
    """battery.endurance (steps of charge) against a NumPy discharge in steps of 0.25 s of
    time, from 5.5 hours to 8 minutes: within 0.1 %."""
    truth = _numpy_time_to_cutoff(pack, watts, 1.0 if watts < 10 and pack.q > 1 else 0.25)
    got = float(battery.endurance(battery.derive(pack), np.float32(watts)))
    assert got == pytest.approx(truth, rel=1e-3)


def test_endurance_is_computed_flight_by_flight():
    """Each entry of a batch is its own discharge (NaN where invalid or not positive), and
    nothing in its program reduces over the batch (which made a sharded sweep's devices wait
    on one another once per Euler step of the longest discharge)."""
    m = battery.derive(BatteryParams())
    power = np.asarray([20.0, -1.0, np.nan, 80.0, 20.0], np.float32)
    valid = np.asarray([True, True, True, True, False])
    both = np.asarray(battery.endurance(m, power, valid=valid))
    alone = [float(battery.endurance(m, np.float32(p))) for p in (20.0, 80.0)]
    np.testing.assert_allclose(both[[0, 3]], alone, rtol=1e-6)
    assert np.isnan(both[[1, 2, 4]]).all() and both[0] > 3 * both[3]
    jaxpr = str(jax.make_jaxpr(lambda p: battery.endurance(m, p))(power))
    assert "scan" in jaxpr and "while" not in jaxpr and "reduce_" not in jaxpr


def test_voltage_sag_caps_the_rotor_forces():
    """With the sag on, a nearly empty pack (V well below V_full) caps every rotor force at
    F_max (V / V_full)^2; without it the same flight keeps the full limit."""
    low = quadjax.get_scenario(1).params._replace(
        battery=BatteryParams(soc0=12.0), plant=quadjax.PhysParams(f_max=2.0)
    )
    sag = quadjax.simulate(1, duration=2.0, params=low, voltage_sag=True)
    plain = quadjax.simulate(1, duration=2.0, params=low)
    v_full = battery.pack(BatteryParams()).v_full
    v0 = sag.arrays()["voltage"]
    cap = 2.0 * (v0 / v_full) ** 2
    assert np.all(sag.arrays()["forces"] <= cap[:, None] + 1e-4)
    assert cap.max() < 1.7 and plain.arrays()["forces"].max() > cap.max() + 0.1
