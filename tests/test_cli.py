import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from quadjax.app import cli
from quadjax.app.cli import COMMANDS, main
from tests.helpers import run_cli

KEYS = ("t", "pos", "pos_ref", "att", "att_ref", "pos_hat", "att_hat", "forces", "power")


def test_simulate_writes_trajectory_figures_and_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "1", "--duration", "2", "--out", str(out)]) == 0
    data = np.load(out / "trajectory.npz")
    n = len(data["t"])
    assert abs(data["t"][-1] - 2.0) < 1e-4
    for key in KEYS:
        assert key in data and data[key].shape[0] == n
    assert data["pos"].shape == (n, 3) and data["forces"].shape == (n, 4)
    for fig in ("position", "attitude", "forces", "path3d"):
        assert (out / f"{fig}.png").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == 1 and summary["metrics"]["energy_j"] > 0
    assert summary["observer_xy"] == "virtual"
    assert "energy_j" in capsys.readouterr().out  # the printout comes from the metrics table


def test_observer_form_flag_reaches_the_flight_and_its_summary(tmp_path):
    out = tmp_path / "thrust"
    args = ["simulate", "--scenario", "3", "--duration", "1.5", "--observer-xy", "thrust"]
    assert main([*args, "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["observer_xy"] == "thrust"
    paper = tmp_path / "paper"
    assert main([*args[:-2], "--out", str(paper)]) == 0
    pitch = lambda d: np.abs(np.load(d / "trajectory.npz")["att"][:, 1]).max()  # noqa: E731
    assert pitch(out) > 2 * pitch(paper)  # the thrust reading pitches far more in scenario 3


def test_gains_file_changes_the_flight(tmp_path):
    (tmp_path / "g.json").write_text(json.dumps({"c1": [0.3, 0.4, 1, 3, 5, 6.0]}))
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "--scenario", "1", "--duration", "1", "--out", str(a)]) == 0
    args = ["simulate", "--scenario", "1", "--duration", "1", "--out", str(b)]
    assert main(args + ["--gains", str(tmp_path / "g.json")]) == 0
    assert not np.allclose(
        np.load(a / "trajectory.npz")["pos"], np.load(b / "trajectory.npz")["pos"]
    )


@pytest.mark.parametrize(
    "args,field",
    [
        (["--scenario", "7"], "scenario"),
        (["--scenario", "1", "--dt", "-1"], "dt"),
        (["--scenario", "1", "--duration", "0"], "duration"),
        (["--scenario", "1", "--seed", "-3"], "seed"),
    ],
)
def test_bad_input_exits_2_with_one_line_naming_the_field(tmp_path, args, field):
    r = run_cli("simulate", *args, "--out", tmp_path / "x")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert field in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_out_with_results_needs_force(tmp_path):
    out = tmp_path / "run"
    args = ["simulate", "--scenario", "1", "--duration", "0.5", "--out", str(out)]
    assert main(args) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(args[:-2] + ["--duration", "0.7", "--out", str(out)]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert main(args + ["--force"]) == 0


def test_distributed_flags_fail_in_one_line(tmp_path):
    for args, flag in ((["--processes", "0"], "--processes"), (["--cluster"], "--cluster")):
        r = subprocess.run([sys.executable, "-m", "quadjax", "sweep", "--seeds", "2", "--duration",
                            "0.1", "--out", str(tmp_path / flag[2:]), *args],
                           capture_output=True, text=True, timeout=120)  # fmt: skip
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith(f"quadjax sweep: error: {flag}")


def test_main_in_a_running_session_leaves_xla_flags_alone(tmp_path, capsys, monkeypatch):
    """Once JAX's backend is up (conftest starts it) the CLI's device setting can no longer
    take effect: main() run in-process leaves XLA_FLAGS alone (the commands a session starts
    later inherit it)."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert main(["sweep", "--seeds", "0", "--out", str(tmp_path / "o")]) == 2
    assert "XLA_FLAGS" not in os.environ
    capsys.readouterr()


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_every_help_prints(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"] if command else ["--help"])
    assert e.value.code == 0 and "usage: quadjax" in capsys.readouterr().out


def test_the_cli_keeps_compiled_flights_in_the_users_cache(tmp_path, monkeypatch):
    """Without JAX_COMPILATION_CACHE_DIR the CLI turns on JAX's persistent cache under
    $XDG_CACHE_HOME/quadjax/jax; QUADJAX_CACHE=off and an explicit folder are respected."""
    import jax

    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
        monkeypatch.setenv("QUADJAX_CACHE", "off")
        assert cli.runtime.compilation_cache() is None
        monkeypatch.delenv("QUADJAX_CACHE")
        path = cli.runtime.compilation_cache()
        assert path == tmp_path / "quadjax" / "jax" and path.is_dir()
        assert jax.config.jax_compilation_cache_dir == str(path)
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
        assert cli.runtime.compilation_cache() is None  # JAX reads the user's own folder itself
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


@pytest.mark.parametrize(
    "argv,whole",
    [
        (["sweep", "--scenario", "2", "--seeds", "1000", "--inertia-spread", "0.4",
          "--duration", "60"], True),  # the README's: 60 M flight-steps
        (["sweep", "--seeds", "4096", "--duration", "10"], True),
        (["sweep", "--scenario", "2", "--seeds", "64", "--duration", "10"], False),
        (["sweep", "--seeds", "1000", "--duration", "-1"], False),  # refused later, by the command
        (["compare"], True),
        (["compare", "--seeds", "8", "--duration", "1"], False),
        (["tune", "--scenario", "2", "--steps", "4", "--batch", "64", "--duration", "10"], False),
        (["simulate", "--scenario", "1"], False),
    ],
)  # fmt: skip
def test_only_sweeps_large_enough_compile_their_loops_whole(argv, whole):
    """The rule of cli.runtime.whole_loops_pay: a sweep (or compare) of at least
    WHOLE_LOOPS_MIN_FLIGHT_STEPS flight-steps; never a command that differentiates."""
    from quadjax.app import cli

    assert cli.runtime.whole_loops_pay(cli.parser.build_parser().parse_args(argv)) is whole


def test_compare_runs_from_the_command_line(tmp_path):
    """The README's compare command, small: it ran into an AttributeError before any flight
    (its folder record named options the parser does not have)."""
    out = tmp_path / "cmp"
    r = run_cli("compare", "--controllers", "afbc", "--seeds", "8", "--duration", "0.5",
                "--envelope", "0", "--out", out)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (out / "compare.csv").read_text().count("\n") == 3  # a header, scenarios 2 and 3
    assert "Traceback" not in r.stderr


def test_every_gradient_command_compiles_its_loops_of_steps_whole_by_one_rule(monkeypatch):
    """The rule of cli.runtime.gradient_loops_flag: the tuner by adam and the searches get
    the flag sized for the flights each device differentiates (two devices here; a batch
    that does not divide stays whole on one), in float32 bytes, or for a worst-case
    search's trials beside them, up to five times as many; an adversarial run,
    another method, a command without gradients or another platform gets none."""
    from quadjax._base import compiling

    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)

    def flag(*argv):
        return cli.runtime.gradient_loops_flag(cli.parser.build_parser().parse_args(argv))

    with jax.enable_x64(False):
        assert flag("tune", "--batch", "64") == compiling.step_loops_flag(32)
        assert flag("tune", "--batch", "16") == compiling.step_loops_flag(16)
        assert flag("tune", "--batch", "64", "--adversarial") is None
        assert flag("tune", "--method", "cmaes") is None
        assert flag("tune", "--batch", "-3") is None  # refused by the command's own checks
        # 16 starts, 8 a device; 80 trials beside them, 40 a device, at most 5 x 8
        assert flag("worst-case") == compiling.step_loops_flag(40)
        assert flag("worst-case", "--trials", "2") == compiling.step_loops_flag(16)
        assert flag("worst-case", "--trials", "8") == compiling.step_loops_flag(40)
        assert flag("worst-case", "--starts", "5", "--trials", "1") == compiling.step_loops_flag(5)
        assert flag("sensitivity", "--seeds", "64") == compiling.step_loops_flag(32)
        assert flag("failure-prob", "--method", "form") == compiling.step_loops_flag(4)
        assert flag("failure-prob", "--method", "subset") is None
        assert flag("simulate") is None and flag("sweep") is None
        monkeypatch.setenv("JAX_PLATFORMS", "cuda")
        assert flag("tune", "--batch", "64") is None
    assert compiling.step_loops_flag(32).endswith("=800000")
    assert compiling.step_loops_flag(32, itemsize=8).endswith("=1600000")
