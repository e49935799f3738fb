"""Jupyter exploration: a live explorer panel and flight animations (the ``jupyter`` extra:
ipywidgets; animations need only matplotlib, which brings pillow).

:func:`explore` builds an ipywidgets panel: log-scale sliders for each subsystem's gains
(the controller's tunable ones: for the AFBC c1, c2, gamma and the observer's k1, k2),
the inertia factors, the gust scale and seed, and pickers for the controller, the
scenario and the realism level. Every change flies the flight again and updates the
paper's tracking, error, attitude and force plots in place. A slider never recompiles:
gains, factors, gust scale and seed are traced parameters of one compiled rollout (a
picker that changes the loop's static configuration compiles that configuration once).
"Save gains" writes a gains file that ``--gains`` reads.

:func:`animate` draws a 3-D animation of a flight: the body frame (the four arms and the
thrust axis), the reference path and the trail, with the time and the tilt on each frame,
saved as a GIF (pillow) or an MP4 (where ffmpeg exists).
"""

from __future__ import annotations

import io
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base.validation import ValidationError, check_range, fail
from quadjax.app import api, inputs
from quadjax.loop import metrics
from quadjax.loop.closed_loop import rollout_jit
from quadjax.loop.disturbance import perturb
from quadjax.loop.scenarios import SCENARIOS, scenario_at
from quadjax.models.controllers import CONTROLLERS, get_controller
from quadjax.params import REALISM, SUBSYSTEMS, as_arrays

#: Interval between plotted samples [s]: coarse enough that a redraw stays well under a
#: second for a 20 s flight, fine enough for the paper's plots.
PLOT_DT = 0.02
#: The panel's sizes: every slider's box is at least this wide (its track 150 px or more
#: beside the label and the readout), and the grid puts as many in a row as the
#: notebook's width holds (two in a 1000 px notebook, three from 1040 px).
SLIDER_MIN_PX, LABEL_PX = 330, 90
FIGURE_DPI = 80


def png_of(fig) -> bytes:
    """``fig`` drawn once by Agg and packed as a quickly compressed PNG: half the time of
    ``savefig``, which lays the figure out and draws it a second time."""
    from PIL import Image

    fig.canvas.draw()
    rgba = Image.frombuffer("RGBA", fig.canvas.get_width_height(), fig.canvas.buffer_rgba())
    buf = io.BytesIO()
    rgba.save(buf, "PNG", compress_level=1)
    return buf.getvalue()


def _grid(w, children):
    """A grid that reflows: as many columns of at least SLIDER_MIN_PX as the width holds."""
    return w.GridBox(children, layout=w.Layout(
        grid_template_columns=f"repeat(auto-fill, minmax({SLIDER_MIN_PX}px, 1fr))",
        grid_gap="2px 12px", width="100%",
    ))  # fmt: skip


def _section(w, title: str):
    return w.HTML(f"<b>{title}</b>", layout=w.Layout(margin="6px 0 0 0"))


def _flow(w, children):
    """A row that wraps at the notebook's edge."""
    return w.HBox(children, layout=w.Layout(flex_flow="row wrap", width="100%"))


def _require_widgets():
    try:
        import ipywidgets
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError(
            "quadjax.explore needs ipywidgets: pip install 'quadjax[jupyter]'"
        ) from None
    return ipywidgets


def _check_choices(scenario, duration, controller, realism):
    """The explorer's arguments, checked as the CLI checks them (before any widget exists)."""
    if isinstance(scenario, bool) or scenario not in SCENARIOS:
        fail("scenario", scenario, f"one of {', '.join(map(str, SCENARIOS))}")
    if controller not in CONTROLLERS:
        fail("controller", controller, f"one of {', '.join(CONTROLLERS)}")
    if realism not in REALISM:
        fail("realism", realism, f"one of {', '.join(REALISM)}")
    if isinstance(duration, bool) or not isinstance(duration, (int, float)):
        fail("duration", duration, "a number of seconds in (0, 600]")
    check_range("duration", duration, 0.0, 600.0, lo_open=True, hi_open=False)


class Traces:
    """The paper's tracking, error, attitude and force plots of one flight, drawn by Agg
    into PNG bytes (:meth:`show`). A Figure of its own, never pyplot's: a notebook then
    shows no static copy of it beside a panel, and no session outside one prints its repr.
    ``lines`` holds the lines by name (``"x"``, ``"x_ref"``, ``"error_x"``, ``"phi"``,
    ``"F1"``, ...)."""

    def __init__(self, figsize=(11, 6)):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=figsize, dpi=FIGURE_DPI)
        FigureCanvasAgg(fig)
        axes = fig.subplots(2, 2)
        self.figure, self.axes, self.lines = fig, axes, {}
        t = [0.0]
        panels = [
            (axes[0, 0], "position [m]", [("x", "C0"), ("y", "C1"), ("z", "C2")], True),
            (axes[0, 1], "position error [m]", [("error_x", "C0"), ("error_y", "C1"),
                                                ("error_z", "C2")], False),
            (axes[1, 0], "attitude [deg]", [("phi", "C0"), ("theta", "C1"), ("psi", "C2")], True),
            (axes[1, 1], "rotor force [N]", [(f"F{j}", f"C{j - 1}") for j in range(1, 5)], False),
        ]  # fmt: skip
        for ax, ylabel, names, with_ref in panels:
            for name, c in names:
                (self.lines[name],) = ax.plot(t, t, color=c, lw=1.0, label=name)
                if with_ref:
                    (self.lines[f"{name}_ref"],) = ax.plot(t, t, color=c, lw=1.0, ls="--")
            ax.set_ylabel(ylabel)
            ax.set_xlabel("t [s]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()

    def show(self, flight) -> bytes:
        """Set the lines to ``flight``'s recorded samples and draw: PNG bytes."""
        s = flight.samples
        t = s.t
        series = {
            **{a: s.pos[:, i] for i, a in enumerate("xyz")},
            **{f"{a}_ref": s.pos_ref[:, i] for i, a in enumerate("xyz")},
            **{f"error_{a}": s.pos[:, i] - s.pos_ref[:, i] for i, a in enumerate("xyz")},
            **{a: np.degrees(s.att[:, i]) for i, a in enumerate(("phi", "theta", "psi"))},
            **{f"{a}_ref": np.degrees(s.att_ref[:, i])
               for i, a in enumerate(("phi", "theta", "psi"))},
            **{f"F{j + 1}": s.forces[:, j] for j in range(4)},
        }  # fmt: skip
        for name, y in series.items():
            self.lines[name].set_data(t, y)
        for ax in self.axes.flat:
            ax.relim()
            ax.autoscale_view()
        return png_of(self.figure)


class Explorer:
    """The state behind :func:`explore`'s panel. Attributes a notebook (or a test) may use:

    - ``widget``: the ipywidgets panel to display;
    - ``sliders``: ``{"c2.x": FloatLogSlider, ..., "inertia_x": ..., "gust_scale": ...,
      "seed": ...}``; setting a value reflies and redraws;
    - ``pickers``: ``{"controller", "scenario", "realism"}`` dropdowns;
    - ``figure`` and ``lines``: the matplotlib figure and its lines by name (``"x"``,
      ``"x_ref"``, ``"error_x"``, ``"phi"``, ``"F1"``, ...);
    - ``flight``: the last :class:`~quadjax.app.api.Flight`; ``last_redraw_s``: the time from
      the change to the redrawn figure.
    """

    def __init__(self, scenario=1, *, duration=20.0, controller="afbc", realism="off",
                 gains_path="gains.json"):  # fmt: skip
        w = _require_widgets()
        _check_choices(scenario, duration, controller, realism)
        self._w = w
        self.duration = duration
        self.gains_path = gains_path
        self.pickers = {
            "controller": w.Dropdown(options=list(CONTROLLERS), value=controller,
                                     description="controller"),
            "scenario": w.Dropdown(options=list(SCENARIOS), value=scenario, description="scenario"),
            "realism": w.Dropdown(options=list(REALISM), value=realism, description="realism"),
        }  # fmt: skip
        self._build_scenario()
        self.sliders = {}
        self._gain_box = w.VBox(layout=w.Layout(width="100%"))
        self._make_gain_sliders()
        wide = {"layout": w.Layout(width="auto", min_width=f"{SLIDER_MIN_PX}px"),
                "style": {"description_width": f"{LABEL_PX}px"}}  # fmt: skip
        other = {
            **{f"inertia_{a}": w.FloatSlider(value=1.0, min=0.5, max=1.5, step=0.01,
                                             description=f"I{a} factor", **wide) for a in "xyz"},
            "gust_scale": w.FloatSlider(value=1.0, min=0.0, max=3.0, step=0.05,
                                        description="gust scale", **wide),
            "seed": w.BoundedIntText(value=0, min=0, max=2**31 - 1, description="gust seed",
                                     **wide),
        }  # fmt: skip
        self.sliders.update(other)
        for s in other.values():
            s.observe(self._changed, names="value")
        for p in self.pickers.values():
            p.observe(self._picked, names="value")
        self.save_button = w.Button(description="save gains", icon="save")
        self.save_button.on_click(lambda _: self.save_gains())
        self.status = w.HTML(layout=w.Layout(width="auto"))
        self.image = w.Image(format="png", layout=w.Layout(width="100%", max_width="1100px"))
        self._make_figure()
        self.widget = w.VBox([
            _flow(w, [*self.pickers.values(), self.save_button]), self._gain_box,
            _section(w, "plant and gusts"), _grid(w, list(other.values())), self.status,
            self.image,
        ], layout=w.Layout(width="100%"))  # fmt: skip
        self._honest_controls()
        self.refly()

    # -- building ---------------------------------------------------------------------

    def _build_scenario(self):
        self.scenario = scenario_at(
            self.pickers["scenario"].value, self.duration, str(self.pickers["realism"].value),
            controller=str(self.pickers["controller"].value), record_every=max(1, round(PLOT_DT / 1e-3)),
        )  # fmt: skip

    def _make_gain_sliders(self):
        """One log-scale slider per gain and channel, in two groups, each under its heading
        and all in view: the attitude loops (phi, theta, psi) and the position loops (z, x,
        y)."""
        w = self._w
        ctrl = get_controller(str(self.pickers["controller"].value))
        gains = self.scenario.params.gains
        for k in [k for k in self.sliders if "." in k]:
            del self.sliders[k]
        groups = {"attitude": [], "position": []}
        for name in ctrl.tunable:
            values = np.asarray(getattr(gains, name), float)
            labels = SUBSYSTEMS if values.shape == (6,) else [str(i) for i in range(len(values))]
            for i, (sub, v) in enumerate(zip(labels, values, strict=True)):
                s = w.FloatLogSlider(
                    value=v, base=10, min=np.log10(v) - 1.5, max=np.log10(v) + 1.5, step=0.01,
                    description=f"{name} {sub}", readout_format=".3g", continuous_update=False,
                    layout=w.Layout(width="auto", min_width=f"{SLIDER_MIN_PX}px"),
                    style={"description_width": f"{LABEL_PX}px"},
                )  # fmt: skip
                s.observe(self._changed, names="value")
                self.sliders[f"{name}.{sub}"] = s
                groups["attitude" if i < 3 else "position"].append(s)
        self._gain_box.children = [
            _section(w, "attitude loops (phi, theta, psi)"), _grid(w, groups["attitude"]),
            _section(w, "position loops (z, x, y)"), _grid(w, groups["position"]),
        ]  # fmt: skip

    def _honest_controls(self):
        """Disable, with a tooltip saying why, what cannot act in this scenario."""
        gusts = self.scenario.config.wind
        why = "" if gusts else (f"scenario {self.pickers['scenario'].value} has no gusts: "
                                "pick scenario 2 to fly them")  # fmt: skip
        for key in ("gust_scale", "seed"):
            self.sliders[key].disabled = not gusts
            self.sliders[key].tooltip = why

    def _make_figure(self):
        self.traces = Traces()
        self.figure, self.axes, self.lines = self.traces.figure, self.traces.axes, self.traces.lines

    # -- flying -------------------------------------------------------------------------

    def params(self):
        """The parameters the sliders set (traced leaves: changing them never recompiles)."""
        p = as_arrays(self.scenario.params)
        g = {k: np.asarray(getattr(p.gains, k)).copy() for k in p.gains._fields}
        for key, s in self.sliders.items():
            if "." in key:
                name, sub = key.split(".")
                labels = (
                    SUBSYSTEMS if g[name].shape == (6,) else [str(i) for i in range(len(g[name]))]
                )
                g[name][list(labels).index(sub)] = s.value
        p = p._replace(gains=as_arrays(type(p.gains)(**g)))
        p = p._replace(wind=p.wind._replace(scale=jnp.asarray(self.sliders["gust_scale"].value,
                                                              p.wind.scale.dtype)))  # fmt: skip
        f = [self.sliders[f"inertia_{a}"].value for a in "xyz"] + [1.0]
        return perturb(p, jnp.asarray(f, p.plant.m.dtype))

    def refly(self):
        """Fly the flight the widgets describe and redraw (also the callback of every
        widget)."""
        t0 = time.perf_counter()
        sc = self.scenario
        key = jax.random.key(int(self.sliders["seed"].value))
        _, samples, m = rollout_jit(self.params(), key, sc.ref_fn, sc.config)
        to_np = lambda t: jax.tree_util.tree_map(np.asarray, t)  # noqa: E731
        self.flight = api.Flight(to_np(samples), to_np(m), sc, int(self.sliders["seed"].value))
        self._redraw()
        self.last_redraw_s = time.perf_counter() - t0
        m = self.flight.metrics  # the flight's own values (a diverged one's, as it flew)
        self.status.value = (f"pos rms {float(metrics.pos_rms(m)):.4f} m, max tilt "
                             f"{float(metrics.max_tilt(m)):.1f} deg"
                             f"{', DIVERGED' if bool(m.diverged) else ''} "
                             f"({self.last_redraw_s:.2f} s)")  # fmt: skip

    def _redraw(self):
        self.image.value = self.traces.show(self.flight)  # the plots live inside the panel only

    def _changed(self, _change):
        self.refly()

    def _picked(self, change):
        config = self.scenario.config
        self._build_scenario()
        if self.scenario.config != config:  # another loop: compiled once, said first
            self.status.value = (f"compiling the flight for {change['owner'].description} "
                                 f"{change['new']} (once; sliders never recompile) ...")  # fmt: skip
        if change["owner"] is self.pickers["controller"]:
            self._make_gain_sliders()
        self._honest_controls()
        self.refly()

    def save_gains(self, path=None) -> Path:
        """Write the sliders' gains as a gains file (``--gains`` reads it)."""
        path = Path(path or self.gains_path)
        try:
            inputs.save_gains(path, self.params().gains, provenance={"source": "quadjax.explore"})
        except OSError as e:
            raise ValidationError(f"gains file {path}: cannot write ({e})") from None
        self.status.value = f"saved {path}"
        return path


def explore(scenario=1, *, duration=20.0, controller="afbc", realism="off"):
    """The explorer panel (an ipywidgets widget) for ``scenario``. Its ``explorer``
    attribute is the :class:`Explorer` behind it, and ``sliders`` its sliders by name:
    ``w.sliders["c2.x"].value = 8.0`` sets the x channel's c2, reflies and redraws. See
    the module docstring."""
    ex = Explorer(scenario, duration=duration, controller=controller, realism=realism)
    # the Explorer and its sliders ride on the widget a notebook displays
    ex.widget.explorer = ex  # pyright: ignore[reportAttributeAccessIssue]
    ex.widget.sliders = ex.sliders  # pyright: ignore[reportAttributeAccessIssue]
    return ex.widget
