"""Structure: the import graph has no cycle, import quadjax leaves matplotlib alone, every
part of the loop has the one step shape, validation errors name fields."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import quadjax
from quadjax.validation import ValidationError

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


def test_import_quadjax_does_not_import_matplotlib():
    code = "import quadjax, sys; assert 'matplotlib' not in sys.modules; quadjax.plotting"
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
            [sys.executable, "-m", "quadjax.cli", "simulate", "--duration", "0.1", "--out", out],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "--out" in r.stderr
