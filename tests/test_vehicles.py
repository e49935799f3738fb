"""Vehicles and waypoint references, checked against physics: hover thrust is the weight,
the hover is stable, the controllers' nominal model is the flown vehicle, the waypoint
spline passes through its points with continuous derivatives and is differentiable in
them, and the paper's vehicle gives the paper's numbers to the bit."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
from quadjax.app import inputs
from quadjax.app.cli import main
from quadjax.loop import disturbance
from quadjax.loop.scenarios import build
from quadjax.models import reference, vehicles
from quadjax.params import PhysParams

#: A vehicle file of our own (not a preset): a 1.2 kg, 450 mm class frame.
FRAME = {"m": 1.2, "l": 0.225, "ix": 0.011, "iy": 0.011, "iz": 0.021, "ir": 6e-5,
         "b": 1.1e-5, "d": 1.5e-7, "f_max": 8.0}  # fmt: skip


@pytest.fixture(scope="module")
def frame_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("vehicle") / "frame.json"
    path.write_text(json.dumps(FRAME))
    return path


def _hover(vehicle, controller="afbc", duration=30.0):
    f = quadjax.simulate(build(1, duration=duration, vehicle=vehicle, reference="hover",
                               controller=controller))  # fmt: skip
    s = f.samples
    err = np.linalg.norm(np.asarray(s.pos) - np.asarray(s.pos_ref), axis=1)
    return f, np.asarray(s.t), err, np.asarray(s.forces).sum(axis=1)


@pytest.mark.parametrize("name", [*vehicles.PRESETS, "file"])
def test_hover_thrust_is_the_weight_and_the_hover_is_stable(name, frame_file):
    vehicle = inputs.vehicle_preset_or_file(frame_file) if name == "file" else name
    f, t, err, thrust = _hover(vehicle)
    p = f.scenario.params.plant
    weight = float(p.m * p.g)
    assert not f.metrics.diverged
    # level hover at rest: the rotors carry the weight (to 2 %), as the plant's equilibrium
    np.testing.assert_allclose(thrust[t > 25].mean(), weight, rtol=0.02)
    np.testing.assert_allclose(np.asarray(quadjax.models.plant.hover_forces(p)).sum(), weight,
                               rtol=1e-6)  # fmt: skip
    # stable: started off its equilibrium (the observer 1 m off in z), the error decays
    assert err[-1] < 0.05 and err[-1] < 0.5 * err[(t > 4) & (t < 6)].max(), (err[-1], name)


@pytest.mark.parametrize("controller", ["backstepping", "pid", "geometric"])
def test_model_based_controllers_hover_a_crazyflie_on_its_own_model(controller):
    """The controllers that use the model (input gains, mass and inertia) take the flown
    vehicle's nominal values: each holds a 27 g Crazyflie's hover with the weight's thrust."""
    f, t, err, thrust = _hover("crazyflie2", controller, duration=15.0)
    p = f.scenario.params.nominal
    assert p == vehicles.PRESETS["crazyflie2"] and not f.metrics.diverged
    np.testing.assert_allclose(thrust[t > 12].mean(), float(p.m * p.g), rtol=0.02)
    assert err[-1] < 0.05, err[-1]


def test_the_vehicle_is_the_nominal_model_and_the_spreads_perturb_around_it():
    v = vehicles.PRESETS["f450"]
    one, three = build(1, vehicle="f450"), build(3, vehicle="f450")
    assert one.params.plant == v and one.params.nominal == v
    assert three.params.nominal == v  # scenario 3: the plant's inertia +40 %, mass kept
    np.testing.assert_allclose([three.params.plant.ix, three.params.plant.iz, three.params.plant.m],
                               [1.4 * v.ix, 1.4 * v.iz, v.m])  # fmt: skip
    factors = jnp.asarray([[0.6], [1.2], [1.0], [1.3]])  # Ix, Iy, Iz, m of one flight
    p = disturbance.perturb(quadjax.params.as_arrays(one.params), factors)
    np.testing.assert_allclose(np.ravel([p.plant.ix, p.plant.iy, p.plant.m]),
                               [0.6 * v.ix, 1.2 * v.iy, 1.3 * v.m], rtol=1e-6)  # fmt: skip


def test_the_paper_vehicle_gives_the_paper_numbers_to_the_bit():
    a = quadjax.simulate(build(2, duration=2.0), seed=3)
    b = quadjax.simulate(build(2, duration=2.0, vehicle="paper", reference="scenario"), seed=3)
    for x, y in zip(jax.tree_util.tree_leaves(a.metrics), jax.tree_util.tree_leaves(b.metrics),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.samples.pos, b.samples.pos)


def test_a_vehicle_file_round_trips_through_vehicle_show(tmp_path, frame_file):
    shown = subprocess.run([sys.executable, "-m", "quadjax", "vehicle", "--show", str(frame_file)],
                           capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert json.loads(shown) == {**FRAME, "g": 9.81}
    cf = subprocess.run([sys.executable, "-m", "quadjax", "vehicle", "--show", "crazyflie2"],
                        capture_output=True, text=True, check=True).stdout  # fmt: skip
    (tmp_path / "cf.json").write_text(cf)
    assert inputs.vehicle_preset_or_file(tmp_path / "cf.json") == vehicles.PRESETS["crazyflie2"]
    help_text = subprocess.run([sys.executable, "-m", "quadjax", "simulate", "--help"],
                               capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert "crazyflie2" in help_text and "Crazyflie" in help_text


@pytest.mark.parametrize(
    "change, field",
    [({"m": float("nan")}, "m"), ({"f_max": 2.0}, "f_max"), ({"iz": 0.05}, "iz"),
     ({"d": 1.0}, "d"), ({"wings": 2}, "wings"), ({"m": "heavy"}, "m"), (None, "l")],
)  # fmt: skip
def test_a_bad_vehicle_file_names_the_file_and_the_field(tmp_path, capsys, change, field):
    d = {k: v for k, v in FRAME.items() if k != "l"} if change is None else {**FRAME, **change}
    path = tmp_path / "v.json"
    path.write_text(json.dumps(d).replace("NaN", "NaN"))
    rc = main(["simulate", "--vehicle", str(path), "--duration", "0.2", "--out",
               str(tmp_path / "out")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and str(path) in err and field in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


# -- the waypoint reference --------------------------------------------------------------

TIMES = np.array([0.0, 2.0, 5.0, 9.0, 10.0])
POINTS = np.array([[0, 0, 1, 0], [1, 0, 2, 0.3], [1, 2, 2, 0.6], [0, 1, 1, 0.0], [0, 0, 1, 0]],
                  np.float64)  # fmt: skip


def test_the_waypoint_spline_interpolates_and_is_c2_at_rest_at_its_ends():
    with jax.enable_x64(True):
        p = reference.waypoint_params(TIMES, POINTS)
        at = jax.vmap(lambda t: reference.waypoints(t, p))(jnp.asarray(TIMES))
        np.testing.assert_allclose(at, POINTS, atol=1e-12)  # through every point at its time
        vel = lambda t: reference.evaluate(reference.waypoints, t, p)[1]  # noqa: E731
        acc = lambda t: reference.acceleration(reference.waypoints, t, p)  # noqa: E731
        np.testing.assert_allclose(vel(0.0), 0.0, atol=1e-12)  # at rest at both ends
        np.testing.assert_allclose(vel(10.0), 0.0, atol=1e-12)
        eps = 1e-7
        for tk in TIMES[1:-1]:  # velocity and acceleration continuous at the knots
            np.testing.assert_allclose(vel(tk - eps), vel(tk + eps), atol=1e-5)
            np.testing.assert_allclose(acc(tk - eps), acc(tk + eps), atol=1e-5)
        # the third derivative jumps (a cubic spline): the test can see a discontinuity
        jerk = lambda t: jax.jvp(acc, (t,), (1.0,))[1]  # noqa: E731
        assert np.abs(jerk(2.0 - eps) - jerk(2.0 + eps)).max() > 1e-3


def test_the_waypoint_spline_is_differentiable_in_its_points():
    """Autodiff of a point of the path with respect to the waypoints equals central finite
    differences (float64), so a notebook can optimise a path."""
    with jax.enable_x64(True):
        f = lambda pts: reference.waypoints(3.7, reference.waypoint_params(TIMES, pts))[:3].sum()  # noqa: E731
        grad = np.asarray(jax.grad(f)(jnp.asarray(POINTS)))
        fd = np.zeros_like(POINTS)
        for idx in np.ndindex(POINTS.shape):
            e = np.zeros_like(POINTS)
            e[idx] = 1e-6
            fd[idx] = (f(jnp.asarray(POINTS + e)) - f(jnp.asarray(POINTS - e))) / 2e-6
        np.testing.assert_allclose(grad, fd, atol=1e-7)
        assert np.abs(grad).max() > 0.1


@pytest.mark.parametrize(
    "text, says",
    [("t,x,y\n0,0,0\n1,1,1\n", "row 1"), ("t,x,y,z\n0,0,0,1\n", "at least 2"),
     ("t,x,y,z\n0,0,0,1\n0,1,1,1\n", "row 3"), ("t,x,y,z\n0,0,0,1\n1,nan,1,1\n", "row 3"),
     ("t,x,y,z\n0,0,0,1\n1,1,1\n", "row 3"), ("t,x,y,z\n0,0,0,1\n1,a,1,1\n", "row 3")],
)  # fmt: skip
def test_a_bad_waypoint_csv_names_the_row(tmp_path, text, says):
    path = tmp_path / "wp.csv"
    path.write_text(text)
    with pytest.raises(quadjax.ValidationError, match=says) as e:
        inputs.load_waypoints(path)
    assert str(path) in str(e.value)


def test_a_flight_tracks_waypoints_from_a_csv(tmp_path):
    path = tmp_path / "wp.csv"
    path.write_text("t,x,y,z,psi\n0,0,0,1,0\n4,1,0,1.5,0.2\n8,1,1,2,0\n12,0,0,1,0\n")
    wp = inputs.load_waypoints(path)
    f = quadjax.simulate(build(1, duration=14.0, reference=wp, vehicle=PhysParams()))
    s = f.samples
    t, ref = np.asarray(s.t), np.asarray(s.pos_ref)
    for tk, pk in zip(wp.times, wp.points, strict=True):
        np.testing.assert_allclose(ref[np.argmin(np.abs(t - tk))], pk[:3], atol=2e-3)
    err = np.linalg.norm(np.asarray(s.pos) - ref, axis=1)
    assert err[t >= 5].max() < 0.5 and not f.metrics.diverged


def test_similar_gains_fly_a_scaled_vehicle_on_the_same_path():
    """Dynamic similarity: a vehicle with twice the paper's mass, inertia, rotor constants
    and force limit has half its input gains; the paper's gains carried to it
    (``similar_gains``: the AFBC's c2, gamma, eta doubled) give the same flight, with every
    rotor force doubled."""
    k = 2.0
    p = PhysParams()
    big = p._replace(m=k * p.m, ix=k * p.ix, iy=k * p.iy, iz=k * p.iz, ir=k * p.ir, b=k * p.b,
                     d=k * p.d, f_max=k * p.f_max)  # fmt: skip
    np.testing.assert_allclose(
        vehicles.input_gains(big), vehicles.input_gains(p) / [k, k, k, k, 1, 1]
    )
    gains = vehicles.similar_gains(quadjax.Gains(), big)
    np.testing.assert_allclose(
        gains.c2, k * np.asarray(quadjax.Gains().c2) * [1, 1, 1, 1, 0.5, 0.5]
    )
    a = quadjax.simulate(build(1, duration=5.0))
    b = quadjax.simulate(build(1, duration=5.0, vehicle=big, gains=gains))
    np.testing.assert_allclose(b.samples.pos, a.samples.pos, atol=2e-5)
    np.testing.assert_allclose(b.samples.att, a.samples.att, atol=2e-5)
    np.testing.assert_allclose(b.samples.forces, k * np.asarray(a.samples.forces), rtol=1e-4,
                               atol=1e-4)  # fmt: skip
    # the model-based controllers carry the vehicle's model already: their gains stay
    pid = quadjax.get_controller("pid").gains()
    assert vehicles.similar_gains(pid, big) is pid


def test_a_flights_settings_carry_its_vehicle_and_path_for_replay():
    """A worst case's ``flight`` entry holds the vehicle and the waypoints: the scenario
    built back from it flies the same flight."""
    from quadjax.app import api

    wp = reference.waypoint_params(TIMES[:3], POINTS[:3])
    sc = build(1, duration=1.0, vehicle="crazyflie2", reference=wp)
    again = api.from_settings(json.loads(json.dumps(inputs.flight_settings(sc))))
    assert again.params.nominal == sc.params.nominal and again.ref_fn is reference.waypoints
    a, b = quadjax.simulate(sc), quadjax.simulate(again)
    np.testing.assert_array_equal(a.samples.pos, b.samples.pos)
