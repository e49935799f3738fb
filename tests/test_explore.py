"""Jupyter exploration: the explorer panel answers a slider without recompiling, saves a
gains file --gains reads; animations; sweeps as data frames (to_pandas, load_sweep,
plot_sweep)."""

import json

import numpy as np
import pytest

import quadjax
from quadjax.app.cli import main
from quadjax.loop.closed_loop import rollout_jit

from .conftest import jit_cache_size

pytest.importorskip("ipywidgets")
pd = pytest.importorskip("pandas")


def test_a_slider_reflies_and_redraws_without_recompiling(tmp_path):
    w = quadjax.explore(1, duration=1.0)
    ex = w.explorer
    assert {"c1.x", "c2.x", "gamma.z", "k1.phi", "k2.y", "inertia_x", "gust_scale", "seed"} <= set(
        ex.sliders
    )
    before_line = ex.lines["error_x"].get_ydata().copy()
    before_flight = ex.flight.metrics.rms_x
    compiled = jit_cache_size(rollout_jit)
    w.sliders["c2.x"].value = 3 * w.sliders["c2.x"].value  # the widget's documented attribute
    ex.sliders["inertia_y"].value = 1.3
    ex.sliders["seed"].value = 5
    assert jit_cache_size(rollout_jit) == compiled  # the same compiled rollout
    assert not np.array_equal(ex.lines["error_x"].get_ydata(), before_line)
    assert ex.flight.metrics.rms_x != before_flight
    assert ex.flight.scenario.params.gains.c2[4] != ex.sliders["c2.x"].value  # the scenario's
    np.testing.assert_allclose(ex.params().gains.c2[4], ex.sliders["c2.x"].value, rtol=1e-6)
    path = ex.save_gains(tmp_path / "g.json")
    back = quadjax.load_gains(path)
    np.testing.assert_allclose(back.c2[4], ex.sliders["c2.x"].value, rtol=1e-6)
    assert json.loads(path.read_text())["provenance"]["source"] == "quadjax.explore"


def test_animate_writes_a_gif_of_the_flight(tmp_path):
    from PIL import Image

    path = quadjax.animate(quadjax.simulate(1, duration=3), tmp_path / "a.gif")
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames > 10
        delays = []
        for i in range(im.n_frames):
            im.seek(i)
            delays.append(im.info["duration"])
        # real time: the frames are 70 ms of flight apart (15 fps in whole hundredths) and
        # each plays for 70 ms, so the 3 s flight plays in 3 s
        assert set(delays) == {70} and im.n_frames == len(np.arange(0, 3 + 1e-9, 0.07))
    with pytest.raises(quadjax.ValidationError, match="path"):
        quadjax.animate(quadjax.simulate(1, duration=0.5), tmp_path / "a.png")


@pytest.mark.optimized  # exact bits of the users' program
def test_a_sweep_is_a_frame_and_its_folder_loads_back(tmp_path, capsys):
    r = quadjax.run_sweep(
        quadjax.build(2, duration=2), quadjax.SweepSpec(count=8, inertia_spread=0.4)
    )
    df = r.to_pandas()
    assert len(df) == 8 and {"rms_x", "diverged", "inertia_y", "controller"} <= set(df.columns)
    assert df.diverged.dtype == bool and df["index"].tolist() == list(range(8))
    np.testing.assert_array_equal(df.rms_x.to_numpy(), r.column("rms_x"))
    out = tmp_path / "sw"
    args = ["sweep", "--scenario", "2", "--seeds", "8", "--duration", "2", "--envelope", "4",
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    loaded = quadjax.load_sweep(out)
    np.testing.assert_array_equal(loaded.table, r.table)  # the same draws, the same numbers
    assert loaded.spec.count == 8 and loaded.envelope["pos_err"].shape[0] == 4
    pd.testing.assert_frame_equal(loaded.to_pandas(), df)
    figs = quadjax.plot_sweep(loaded)
    assert set(figs) == {"rms_vs_inertia", "quantiles_by_iy", "envelope"}
    with pytest.raises(quadjax.ValidationError, match="not a sweep"):
        (tmp_path / "empty").mkdir()
        (tmp_path / "empty" / "summary.json").write_text("{}")
        quadjax.load_sweep(tmp_path / "empty")


def test_cli_simulate_animate(tmp_path):
    assert main(["simulate", "--duration", "1", "--animate", "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "animation.gif").stat().st_size > 1000


def test_the_sweep_dashboard_flies_a_clicked_flight_again():
    """A click on a sweep's scatter flies that row again: its metrics are the row's (the
    gust key and factors drawn as the sweep drew them), and its traces are drawn; a worst
    case opens the same way."""
    pytest.importorskip("ipympl")
    from quadjax.analysis import sampling
    from quadjax.loop import disturbance, metrics

    sc = quadjax.build(2, duration=1.0)
    r = quadjax.run_sweep(sc, quadjax.SweepSpec(6, 0.4, base_seed=11))
    drawn = sampling.draw_disturbance(11, np.array([3]), 0.4, 0.0,
                                      quadjax.params.as_arrays(sc.params), sc.config)  # fmt: skip
    w = quadjax.explore_sweep(r, scenario=sc, worst={"row 3": disturbance.take(drawn, 0)})
    d = w.dashboard
    assert len(d.ax.collections) == 3  # healthy, diverged, the worst case's star
    for i in (0, 4):
        f = d.open(i)
        for name in ("rms_x", "max_pos_err", "energy_j"):
            np.testing.assert_allclose(getattr(f.metrics, name), r.column(name)[i], rtol=1e-5)
        assert d.image.value[:4] == b"\x89PNG" and "flight" in d.status.value

    class Pick:  # what ipympl hands the callback for a click on the healthy points
        artist, ind = d.ax.collections[0], [2]

    d._picked(Pick)
    np.testing.assert_allclose(d.flight.metrics.rms_y, r.column("rms_y")[2], rtol=1e-5)
    d.open("row 3")  # a worst case opens as a row does: here row 3's own disturbance
    assert "row 3" in d.status.value
    np.testing.assert_allclose(d.flight.metrics.rms_x, r.column("rms_x")[3], rtol=1e-5)
    d.pickers["x"].value = "energy_j"  # another axis redraws the scatter
    assert d.ax.get_xlabel() == "energy_j" and metrics.pos_rms(d.flight.metrics) >= 0
