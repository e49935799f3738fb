"""A sweep's dashboard (the ``jupyter`` extra: ipywidgets and ipympl): from "3 flights
failed" to why.

:func:`explore_sweep` shows a scatter of two metrics of a sweep (pickers for each axis;
healthy flights blue, diverged red) and, beside it, the traces of one flight. Clicking a
point flies that flight again (its gust seed and inertia factors, drawn as the sweep drew
them) and draws its position, error, attitude and rotor forces. Worst cases (a
``worst.npz`` of ``quadjax worst-case`` or ``quadjax failure-prob``, or any one-flight
:class:`~quadjax.loop.disturbance.Disturbance`) join the scatter as stars and open the
same way. The scatter is an ipympl canvas (its clicks reach Python); the traces are drawn
by Agg into an image, as the explorer's are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadjax._base.validation import fail
from quadjax.analysis import sampling
from quadjax.analysis.sweep import SweepResult
from quadjax.app import api, explorer
from quadjax.loop import disturbance, metrics
from quadjax.loop.scenarios import build
from quadjax.params import as_arrays

#: The axes a user may pick: every float metric and the two the searches use.
AXES = ("pos_rms", "max_tilt", *(m.name for m in metrics.TABLE if m.kind is float))


def _require():
    """ipywidgets (as the explorer asks for it), and ipympl for the scatter's clicks."""
    w = explorer._require_widgets()
    try:
        import ipympl.backend_nbagg  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("quadjax.explore_sweep needs ipympl: pip install "
                          "'quadjax[jupyter]'") from None  # fmt: skip
    return w


def _scenario_of(result: SweepResult, scenario):
    if scenario is not None:
        return scenario
    cfg = result.summary.get("config", {})
    if "scenario" not in cfg:
        fail("scenario", None, "the Scenario the sweep flew (its summary does not name it)")
    return build(cfg["scenario"], duration=cfg.get("duration"), controller=cfg["controller"],
                 observer_xy=cfg.get("observer_xy", "virtual"))  # fmt: skip


def _axis(m, name: str) -> np.ndarray:
    if name == "pos_rms":
        return np.asarray(metrics.pos_rms(m), float)
    if name == "max_tilt":
        return np.asarray(metrics.max_tilt(m), float)
    return np.asarray(getattr(m, name), float)


class SweepDashboard:
    """The state behind :func:`explore_sweep`: ``widget`` (to display), ``pickers`` (the
    axes), ``figure`` (the scatter), ``traces`` (the flight's figure), ``flight`` (the
    last opened :class:`~quadjax.app.api.Flight`) and :meth:`open` (what a click does)."""

    def __init__(self, result, scenario=None, worst=None):
        w = _require()
        from ipympl.backend_nbagg import Canvas, FigureManager
        from matplotlib.figure import Figure

        if isinstance(result, (str, Path)):
            from quadjax.app.reports import load_sweep

            result = load_sweep(result)
        if not isinstance(result, SweepResult):
            fail("result", type(result).__name__, "a SweepResult or a sweep's folder")
        self.result, self.scenario = result, _scenario_of(result, scenario)
        self.worst = {k: _disturbance_of(v) for k, v in (worst or {}).items()}
        self.worst_metrics = {k: api.simulate(self.scenario, disturbance=d).metrics
                              for k, d in self.worst.items()}  # fmt: skip
        self.pickers = {
            "x": w.Dropdown(options=AXES, value="max_tilt", description="x"),
            "y": w.Dropdown(options=AXES, value="pos_rms", description="y"),
        }
        self.figure = Figure(figsize=(5.5, 4.5), dpi=90)
        self.canvas = Canvas(self.figure)
        FigureManager(self.canvas, 0)
        self.canvas.header_visible = False
        self.ax = self.figure.add_subplot()
        self.traces = explorer.Traces(figsize=(9, 5.5))
        self.image = w.Image(format="png", layout=w.Layout(width="100%", max_width="900px"))
        self.status = w.HTML("click a flight to fly it again")
        for p in self.pickers.values():
            p.observe(lambda _: self.draw_scatter(), names="value")
        self.canvas.mpl_connect("pick_event", self._picked)
        self.widget = w.VBox([
            w.HBox(list(self.pickers.values()), layout=w.Layout(flex_flow="row wrap")),
            w.HBox([self.canvas, self.image], layout=w.Layout(flex_flow="row wrap")),
            self.status,
        ], layout=w.Layout(width="100%"))  # fmt: skip
        self.draw_scatter()

    def draw_scatter(self):
        m = self.result.metrics
        xname, yname = str(self.pickers["x"].value), str(self.pickers["y"].value)
        x, y = _axis(m, xname), _axis(m, yname)
        div = np.asarray(m.diverged, bool)
        ax = self.ax
        ax.clear()
        ax.scatter(x[~div], y[~div], s=10, c="tab:blue", picker=5, label="healthy")
        ax.scatter(x[div], y[div], s=14, c="tab:red", picker=5, label=f"diverged ({div.sum()})")
        for name, wm in self.worst_metrics.items():
            ax.scatter(_axis(wm, xname), _axis(wm, yname),
                       s=120, marker="*", c="black", picker=5, label=name, gid=name)  # fmt: skip
        ax.set_xlabel(xname)
        ax.set_ylabel(yname)
        ax.legend(fontsize=7)
        self._points = (np.flatnonzero(~div), np.flatnonzero(div))
        self.canvas.draw_idle()

    def _picked(self, event):
        gid = event.artist.get_gid()
        if gid in self.worst:
            self.open(gid)
            return
        group = 0 if event.artist is self.ax.collections[0] else 1
        self.open(int(self._points[group][event.ind[0]]))

    def open(self, which):
        """Fly flight ``which`` again (a row of the sweep, or a worst case's name) and draw
        its traces."""
        if isinstance(which, str):
            self.flight = api.simulate(self.scenario, disturbance=self.worst[which])
            label = which
        else:
            self.flight = fly_row(self.result, self.scenario, which)
            label = f"flight {which}"
        m = self.flight.metrics
        self.image.value = self.traces.show(self.flight)
        self.status.value = (f"{label}: pos rms {float(metrics.pos_rms(m)):.4f} m, max tilt "
                             f"{float(metrics.max_tilt(m)):.1f} deg"
                             f"{', DIVERGED' if bool(m.diverged) else ''}")  # fmt: skip
        return self.flight


def _disturbance_of(value):
    if isinstance(value, disturbance.Disturbance):
        return value
    path = Path(value)
    with np.load(path) as z:
        return disturbance.from_arrays({k: np.asarray(z[k]) for k in z.files})


def fly_row(result: SweepResult, scenario, i: int) -> api.Flight:
    """Row ``i`` of a sweep flown again, recorded, with the disturbance the sweep drew for
    it (its gusts and inertia factors, :func:`quadjax.analysis.sampling.draw_disturbance`):
    the same metrics as its row, and a flight that ``simulate(disturbance=...)`` replays."""
    spec = result.spec
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < spec.count:
        fail("flight", i, f"a row of the sweep, an integer in [0, {spec.count})")
    d = sampling.draw_disturbance(spec.base_seed, np.array([i]), spec.inertia_spread,
                                  spec.mass_spread, as_arrays(scenario.params), scenario.config)  # fmt: skip
    return api.simulate(scenario, disturbance=disturbance.take(d, 0))


def explore_sweep(result, scenario=None, worst=None):
    """The dashboard of a sweep (a :class:`~quadjax.analysis.sweep.SweepResult` or its
    ``--out`` folder): a scatter of two metrics where a click flies that flight again and
    shows its traces. ``scenario``: the scenario the sweep flew (default: rebuilt from the
    sweep's summary, with its controller's default gains; give it for a sweep of other
    gains or a vehicle). ``worst``: ``{label: worst.npz path or Disturbance}``, opened the
    same way. Returns the widget; its ``dashboard`` attribute is the
    :class:`SweepDashboard`."""
    d = SweepDashboard(result, scenario, worst)
    d.widget.dashboard = d  # pyright: ignore[reportAttributeAccessIssue]
    return d.widget
