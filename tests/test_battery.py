"""Li-ion battery: datasheet points, SOC bookkeeping, monotone discharge, no NaN past empty,
and the scenario-1 numbers of the paper's Fig. 9."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
from quadjax.models import battery
from quadjax.params import BatteryParams, as_arrays


@pytest.fixture
def model():
    return battery.derive(as_arrays(BatteryParams()))


def test_zero_current_extraction_puts_the_rest_curve_through_the_datasheet_points():
    bp = BatteryParams()
    pk = battery.pack(bp)
    model = battery.derive(as_arrays(bp), "zero_current")
    zero = jnp.zeros(())
    v_full = float(battery.voltage(model, zero, zero, zero))
    assert v_full == pytest.approx(pk.v_full, rel=1e-5)
    v_at_qnom = float(battery.voltage(model, jnp.asarray(pk.q_nom), zero, zero))
    assert v_at_qnom == pytest.approx(pk.v_nom, rel=2e-3)
    v_exp = float(battery.voltage(model, jnp.asarray(pk.q_exp), zero, zero))
    assert pk.v_nom < v_exp < v_full  # end of the exponential zone


def _discharge(model, power, n, dt=1.0):

    def body(s, p):
        i = battery.power_current(s, p, model)
        s2 = battery.advance(s, i, model, dt)
        return s2, (i, s2.voltage, battery.soc(model, s2.it), s2.empty)

    return jax.lax.scan(body, battery.init(model), power * jnp.ones(n))


def test_soc_equals_integral_of_current(model):
    rng = np.random.default_rng(0)
    power = jnp.asarray(rng.uniform(5, 40, size=3000), jnp.float32)

    def body(s, p):
        i = battery.power_current(s, p, model)
        s2 = battery.advance(s, i, model, 0.5)
        return s2, i

    s, current = jax.lax.scan(body, battery.init(model), power)
    expected = 100 * (1 - float(jnp.sum(current)) * 0.5 / 3600 / BatteryParams().q)
    assert float(battery.soc(model, s.it)) == pytest.approx(expected, abs=1e-3)


def test_constant_discharge_voltage_falls_monotonically_and_never_nan(model):
    _, (i, v, soc, empty) = _discharge(model, 60.0, 20000)  # 60 W for 5.5 h: far past empty
    v, soc, empty = np.asarray(v), np.asarray(soc), np.asarray(empty)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(np.asarray(i)))
    alive = ~empty
    assert alive.sum() > 100 and empty[-1]
    assert np.all(np.diff(v[alive]) < 0)  # strictly falling until the cut-off
    assert soc[-1] >= 0 and np.all(np.diff(soc) <= 0)


def test_charge_branch_raises_the_voltage(model):
    it = jnp.asarray(0.5)
    v_rest = battery.voltage(model, it, jnp.zeros(()), jnp.zeros(()))
    v_charge = battery.voltage(model, it, jnp.asarray(-1.0), jnp.asarray(-1.0))
    assert float(v_charge) > float(v_rest) and bool(jnp.isfinite(v_charge))


def test_scenario1_battery_matches_fig9(scenario1_flight):
    s = scenario1_flight.arrays()
    drop = 100 - s["soc"][-1]
    assert 0.5 <= drop <= 0.75
    after = s["t"] >= 10
    assert 10.0 <= s["power"][after].mean() <= 10.8
    np.testing.assert_allclose(s["current"], s["power"] / (0.8 * s["voltage"]), rtol=1e-5)
    assert np.all(np.isfinite(s["voltage"])) and s["voltage"][-1] < s["voltage"][0]


def test_flight_time_to_cutoff_with_a_small_pack():
    sc = quadjax.get_scenario(1)
    # 50 mAh (about 6 min of hover) with the full pack's resistance
    small = sc.params._replace(
        battery=BatteryParams(q=0.05, q_nom=0.904 * 0.05, q_exp=0.049 * 0.05, i_typ=0.05 / 2.3)
    )
    sc = sc.replace(params=small)
    out = quadjax.flight_time(sc.replace(config=sc.config.replace(duration=10.0)), max_hours=0.2)
    assert out["battery_reached_cutoff"] and not out["flight_diverged"]
    hover_current = 10.3 / (0.8 * 25.0)
    assert (
        0.3 * 0.05 * 3600 / hover_current < out["flight_time_s"] < 1.1 * 0.05 * 3600 / hover_current
    )
    assert out["flight_time_estimate_s"] > 0
