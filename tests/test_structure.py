"""Structure: the import graph has no cycle and follows the layer table of
docs/architecture.md, import quadjax leaves matplotlib alone, a controller defined outside
the package flies every job once registered, validation errors name fields."""

import ast
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import pytest

import quadjax
from quadjax._base.validation import ValidationError

PKG = Path(quadjax.__file__).parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _import_graph() -> dict:
    modules = {_module_name(p): p for p in PKG.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):  # every import, deferred ones too
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if node.module.startswith("quadjax"):
                    for alias in node.names:
                        sub = f"{node.module}.{alias.name}"
                        deps.add(sub if sub in modules else node.module)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("quadjax")}
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def test_the_import_graph_has_no_cycle():
    graph = _import_graph()
    state = {}

    def visit(n, path):
        state[n] = "active"
        for d in sorted(graph[n]):
            if d == "quadjax":  # the package facade re-exports; nothing inside imports it
                raise AssertionError(f"{n} imports the package facade")
            if state.get(d) == "active":
                raise AssertionError("import cycle: " + " -> ".join([*path, n, d]))
            if d not in state:
                visit(d, [*path, n])
        state[n] = "done"

    for n in sorted(graph):
        if n not in state and n != "quadjax":
            visit(n, [])


def _layer_table() -> tuple:
    """(layer names, {top-level module or package: layer index}) from the table."""
    text = (PKG.parent / "docs" / "architecture.md").read_text()
    names, layer = [], {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or cells[0] in ("layer", "") or set(cells[0]) <= set("-"):
            continue
        names.append(cells[0])
        for mod in re.findall(r"`([a-z_]+)/?`", cells[1]):
            layer.setdefault(mod, len(names) - 1)
    return names, layer


def _imports(path: Path):
    """Every quadjax module ``path`` imports (function-level ones too), with its line."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "quadjax":
                yield from ((f"quadjax.{a.name}", node.lineno) for a in node.names)
            elif node.module.startswith("quadjax."):
                yield node.module, node.lineno
        elif isinstance(node, ast.Import):
            yield from ((a.name, node.lineno) for a in node.names if a.name.startswith("quadjax."))


def test_every_import_follows_the_layer_table_of_the_architecture_doc():
    names, layer = _layer_table()
    assert len(names) == 6
    tops = {p.stem if p.is_file() else p.name for p in PKG.iterdir()
            if p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists())}  # fmt: skip
    assert set(layer) == tops - {"__init__", "__main__"}, "the table lists the folders"
    wrong = []
    for path in PKG.rglob("*.py"):
        src = _module_name(path)
        if src in ("quadjax", "quadjax.__main__"):
            continue  # the facade re-exports the API; __main__ runs the command line
        top = src.split(".")[1]
        if top not in layer:
            wrong.append(f"{src} is not in the table of docs/architecture.md")
            continue
        for target, line in _imports(path):
            t = target.split(".")[1]
            if t == top:
                continue
            if t not in layer:
                wrong.append(f"{src}:{line} imports {target}, which the table does not list")
            elif layer[t] > layer[top]:
                wrong.append(f"{src}:{line} ({names[layer[top]]}) imports {target} "
                             f"({names[layer[t]]})")  # fmt: skip
    assert not wrong, "\n".join(wrong)


def test_the_layer_check_catches_an_upward_import(tmp_path):
    names, layer = _layer_table()
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from quadjax.app.cli import main\n")
    targets = [t for t, _ in _imports(bad)]
    assert targets == ["quadjax.app.cli"] and layer["app"] > layer["models"]


class ToyGains(NamedTuple):
    """A PD controller's gains, defined outside the package (with the observer's k1, k2)."""

    kp: np.ndarray = quadjax.get_controller("pid").gains().kp
    kd: np.ndarray = quadjax.get_controller("pid").gains().kd
    k1: np.ndarray = quadjax.params.OBSERVER_K1
    k2: np.ndarray = quadjax.params.OBSERVER_K2


def _toy_controller():
    from quadjax.models.controllers import Controller, pid

    def step(state, inputs, params, config):  # the PID's step with no integral action
        g = params.gains
        full = pid.PIDGains(kp=g.kp, ki=0.0 * g.kp, kd=g.kd, i_max=0.0 * g.kp + 1.0, k1=g.k1,
                            k2=g.k2)  # fmt: skip
        return pid.step(state, inputs, params._replace(gains=full), config)

    return Controller(name="toy_pd", gains=ToyGains, init=pid.init, step=step,
                      positive=("kp", "kd", "k1", "k2"), tunable=("kp", "kd"),
                      doc="a PD controller defined in a test", loop_polynomial=pid.loop_polynomial)  # fmt: skip


def test_a_registered_controller_flies_simulate_sweep_and_tune_unchanged():
    from quadjax.models.controllers import CONTROLLERS, register

    toy = register(_toy_controller(), replace=True)
    try:
        flight = quadjax.simulate(1, duration=1.0, controller="toy_pd")
        assert flight.summary()["controller"] == "toy_pd" and not flight.metrics.diverged
        sc = quadjax.build(2, duration=0.5, controller="toy_pd")
        r = quadjax.run_sweep(sc, quadjax.SweepSpec(2, 0.2))
        assert len(r) == 2 and not r.diverged.any()
        res = quadjax.tune(sc, quadjax.TuneSpec(steps=1, batch=2, val_count=2, val_duration=0.5))
        assert type(res.gains) is ToyGains and res.names == ("kp", "kd")
        assert res.order is not None  # its declared loop polynomial gives the ordering
    finally:
        CONTROLLERS.pop(toy.name, None)


def test_register_refuses_a_controller_without_observer_gains_or_declarations():
    from quadjax.models.controllers import register

    toy = _toy_controller()

    class NoObserver(NamedTuple):
        kp: np.ndarray = ToyGains().kp
        kd: np.ndarray = ToyGains().kd

    with pytest.raises(ValidationError, match="k1 and k2"):
        register(toy._replace(name="no_obs", gains=NoObserver, positive=(), tunable=()))
    with pytest.raises(ValidationError, match="loop_polynomial"):
        register(toy._replace(name="undeclared", loop_polynomial="undeclared"))
    with pytest.raises(ValidationError, match="not yet registered"):
        register(toy._replace(name="afbc"))


def test_every_part_of_the_loop_has_the_one_step_shape():
    """step(state, inputs, params, config): four positional parameters, none optional, the
    inputs a NamedTuple, the config the whole SimConfig (docs/architecture.md, One step)."""
    import inspect
    import typing

    from quadjax.models import battery, controllers, observer, plant, wind
    from quadjax.params import SimConfig

    steps = {"plant": plant.step, "observer": observer.step, "wind": wind.step,
             "battery": battery.step}  # fmt: skip
    steps.update({f"controller {c.name}": c.step for c in controllers.CONTROLLERS.values()})
    for name, fn in steps.items():
        params = list(inspect.signature(fn).parameters.values())
        assert len(params) == 4, f"{name}: {[p.name for p in params]}"
        assert all(p.default is inspect.Parameter.empty for p in params), name
        hints = typing.get_type_hints(fn)
        inputs, config = hints[params[1].name], hints[params[3].name]
        assert issubclass(inputs, tuple) and hasattr(inputs, "_fields"), f"{name}: {inputs}"
        assert config is SimConfig, f"{name}: {config}"


def test_import_quadjax_does_not_import_matplotlib_or_optax():
    # both load where they are used (figures; the first tuning run or worst-case search)
    code = ("import quadjax, quadjax.app.cli, sys; assert 'matplotlib' not in sys.modules; "
            "assert 'optax' not in sys.modules; quadjax.plotting")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.parametrize(
    "call,field",
    [
        (lambda: quadjax.simulate(1, dt="a"), "dt"),
        (lambda: quadjax.simulate(1, duration=-1.0), "duration"),
        (lambda: quadjax.simulate(1, gains={"c1": [1, 2]}), "c1"),
        (lambda: quadjax.simulate(1, gains={"zeta": [1] * 6}), "zeta"),
        (lambda: quadjax.simulate(1, gains=[1, 2, 3]), "gains"),
        (lambda: quadjax.simulate(1, controller="lqr"), "controller"),
        (lambda: quadjax.simulate(1, integrator="leapfrog"), "integrator"),
        (lambda: quadjax.simulate(1, colour="red"), "colour"),
        (lambda: quadjax.SimConfig(record_every=-1), "record_every"),
        (lambda: quadjax.SweepSpec(0), "seeds"),
        (lambda: quadjax.TuneSpec(lr=float("nan")), "lr"),
        (lambda: quadjax.dryden_gust(None, 0, 1e-3), "n_steps"),
        (lambda: quadjax.wind_params_from_altitude(-3.0, 3.4), "h_m"),
    ],
)
def test_bad_input_raises_the_library_error_naming_the_field(call, field):
    with pytest.raises(ValidationError) as e:
        call()
    assert field in str(e.value) and "--" not in str(e.value)


def test_gains_as_a_mapping_is_the_notebook_spelling_of_a_gains_file():
    flight = quadjax.simulate(1, duration=2.0, gains={"c1": [0.3, 0.4, 1, 3, 5, 3.5]})
    assert flight.scenario.params.gains.c1[5] == 3.5 and not flight.metrics.diverged


def test_load_gains_names_the_file_not_a_flag(tmp_path):
    junk = tmp_path / "junk.json"
    junk.write_text("{not json")
    with pytest.raises(ValidationError) as e:
        quadjax.load_gains(junk)
    assert str(junk) in str(e.value) and "--" not in str(e.value)


def test_an_out_that_cannot_be_created_exits_2_in_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    for out in (str(blocker / "sub"), "/proc/quadjax-cannot-create/x"):
        r = subprocess.run(
            [sys.executable, "-m", "quadjax", "simulate", "--duration", "0.1", "--out", out],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "--out" in r.stderr


@pytest.mark.optimized
def test_the_optimized_marker_compiles_as_users_do():
    """The suite's harness (tests/conftest.py): a test marked ``optimized`` compiles with
    XLA's optimisations on, here and in the commands it starts; the others with them off."""
    assert not jax.config.read("jax_disable_most_optimizations")
    assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "0"


def test_the_default_suite_compiles_with_most_optimisations_off():
    if os.environ.get("JAX_DISABLE_MOST_OPTIMIZATIONS") == "0":
        pytest.skip("the whole suite was asked to run optimized")
    assert jax.config.read("jax_disable_most_optimizations")
