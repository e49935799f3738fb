"""A fuzzer of the command line: hypothesis draws each command's flags (valid, boundary,
absurd, of the wrong type) and edited input files (truncated, the wrong JSON type, NaN,
huge), with at least one bad value, into an output folder that is absent, empty or holds
a finished run (with or without ``--force``). Every case must be refused as a user expects:

- exit status 1 or 2, never a traceback, the last line ``quadjax CMD: error: ...``;
- within seconds (nothing is compiled before the inputs have passed);
- the ``--out`` folder, and the folder around it, exactly as they were.

The cases run in one process (``tests/fuzz_driver.py``): the default suite draws
:data:`SMALL` of them, the ``slow`` one :data:`LARGE`. docs/reliability.md lists what it
covers and what it found.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

SMALL, LARGE = 60, 600
REFUSAL_S = 10.0  # a refusal comes before any compilation: seconds, not the flight's minute

# -- the values: valid fillers and bad ones, per flag ----------------------------------

NUMBER_BAD = ["nan", "inf", "-inf", "-1", "0", "1e300", "x", "", "1,2"]
COUNT_BAD = ["0", "-3", "1.5", "x", "1e9", "99999999999", ""]

#: Input files, edited: (name, text). Every one is bad for every flag that reads a file.
FILES_BAD = {
    "truncated.json": '{"c1": [1, 2,',
    "list.json": "[1, 2, 3]",
    "string.json": '"gains"',
    "nan.json": '{"c1": [NaN, 1, 1, 1, 1, 1], "x": NaN, "q": NaN}',
    "huge.json": '{"c1": [1e300, 1e300, 1e300, 1e300, 1e300, 1e300], "x": 1e30, "q": 1e30}',
    "unknown.json": '{"not_a_field": 1}',
    "empty.json": "",
    "worst.npz": "PK\x03\x04 truncated",
    "metrics.csv": "index,seed\n0,1\n",
}

COMMON_VALID = {
    "--duration": ["0.5", "1"],
    "--controller": ["afbc", "pid", "backstepping", "geometric"],
    "--observer-xy": ["virtual", "thrust"],
    "--battery": ["paper", "lipo_4s_5000"],
}
COMMON_BAD = {
    "--duration": [*NUMBER_BAD, "1e7"],
    "--controller": ["nope", "", "AFBC"],
    "--rotor-tau": ["0", "-1", "2", "nan", "x"],
    "--battery": ["nope", "@file"],
    "--gains": ["@file"],
    "--sensor-noise": ["@file"],
    "--battery-extraction": ["none"],
}
COMMANDS = {
    "simulate": ({"--scenario": ["1", "2"], "--seed": ["0", "7"], **COMMON_VALID},
                 {"--scenario": ["0", "4", "x"], "--seed": ["-1", "2147483648", "1.5"],
                  "--dt": ["0", "-1", "1", "nan"], "--replay": ["@file", "missing.npz"],
                  "--integrator": ["rk5"], **COMMON_BAD}),
    "sweep": ({"--scenario": ["2"], "--seeds": ["4"], "--inertia-spread": ["0.2"],
               **COMMON_VALID},
              {"--seeds": COUNT_BAD, "--inertia-spread": ["1.0", "-0.1", "nan", "2"],
               "--mass-spread": ["1", "-1"], "--chunk": ["0", "-1", "1000000000000"],
               "--save-every": ["0", "-1", "x"],
               "--envelope": ["-1", "x"], "--processes": ["0", "1000"], **COMMON_BAD}),
    "tune": ({"--scenario": ["2"], "--steps": ["2"], "--batch": ["4"], **COMMON_VALID},
             {"--steps": COUNT_BAD, "--batch": COUNT_BAD, "--lr": ["0", "nan", "100", "x"],
              "--scenario": ["4", "x", "1,4", ""], "--adversary-steps": ["1000000000", "0"],
              "--tune": ["nope"], "--cvar": ["0", "2", "nan"], "--sigma": ["0", "9"],
              "--val-every": COUNT_BAD, **COMMON_BAD}),
    "worst-case": ({"--scenario": ["2"], "--budget": ["64"], **COMMON_VALID},
                   {"--beta": ["-1", "nan", "1e9", "x"], "--budget": [*COUNT_BAD, "10"],
                    "--starts": ["0", "100000"], "--radius": ["-1", "nan"],
                    "--random": ["-1", "x", "1000"], "--margin": ["nope"], **COMMON_BAD}),
    "sensitivity": ({"--scenario": ["2"], "--seeds": ["4"], **COMMON_VALID},
                    {"--seeds": COUNT_BAD, "--metric": ["nope"], **COMMON_BAD}),
    "failure-prob": ({"--scenario": ["2"], "--flights": ["200"], **COMMON_VALID},
                     {"--flights": [*COUNT_BAD, "50"], "--method": ["nope"],
                      "--event": ["flipped", "tilt:", "tilt:120", "error:-1", "tilt:x", ""],
                      **COMMON_BAD}),
    "compare": ({"--seeds": ["4"], "--duration": ["0.5"]},
                {"--controllers": ["nope", "", "afbc,nope"], "--seeds": COUNT_BAD,
                 "--duration": NUMBER_BAD, "--tuned-dir": ["missing-dir"]}),
    "battery": ({"--preset": ["paper"], "--current": ["2"]},
                {"--params": ["@file"], "--current": ["nan", "-1", "1e300", "x"],
                 "--dt": ["0", "-1", "nan"], "--max-hours": ["0", "nan", "1e9"]}),
}  # fmt: skip


@st.composite
def case(draw, command: str):
    """A command line of ``command`` with at least one bad value, and its folder."""
    valid, bad = COMMANDS[command]
    flags = {f: draw(st.sampled_from(v)) for f, v in valid.items() if draw(st.booleans())}
    for f in draw(st.lists(st.sampled_from(sorted(bad)), min_size=1, max_size=2, unique=True)):
        flags[f] = draw(st.sampled_from(bad[f]))
        if flags[f] == "@file":
            flags[f] = "@" + draw(st.sampled_from(sorted(FILES_BAD)))
    if "--current" in flags and "--preset" not in flags and "--params" not in flags:
        flags["--preset"] = "paper"
    if "--adversary-steps" in flags:
        flags["--adversarial"] = None
    state = draw(st.sampled_from(["absent", "empty", "results"]))
    force = draw(st.booleans())
    argv = [command]
    for f, v in flags.items():
        argv += [f] if v is None else [f, v]
    return {"argv": argv, "state": state, "force": force or state == "results" and draw(
        st.booleans())}  # fmt: skip


def _materialise(cases: list, root: Path) -> list:
    """Each case in its own folder: its bad files written, ``--out`` appended."""
    ready = []
    for i, c in enumerate(cases):
        home = root / f"case{i}"
        home.mkdir()
        argv = []
        for a in c["argv"]:
            if a.startswith("@"):
                name = a[1:]
                (home / name).write_text(FILES_BAD[name])
                a = str(home / name)
            argv.append(a)
        if "--replay" in argv and argv[argv.index("--replay") + 1].endswith(".npz"):
            path = Path(argv[argv.index("--replay") + 1])
            if path.exists():  # a worst.json beside it, of the wrong type
                path.with_suffix(".json").write_text("[]")
        out = home / "out"
        argv += ["--out", str(out)] + (["--force"] if c["force"] else [])
        ready.append({"argv": argv, "out": str(out), "state": c["state"]})
    return ready


def _run(cases: list, root: Path) -> list:
    ready = _materialise(cases, root)
    (root / "cases.json").write_text(json.dumps(ready))
    driver = Path(__file__).with_name("fuzz_driver.py")
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    subprocess.run([sys.executable, str(driver), str(root / "cases.json"),
                    str(root / "results.json")], check=True, env=env, timeout=1200,
                   cwd=root)  # fmt: skip
    return list(zip(ready, json.loads((root / "results.json").read_text()), strict=True))


def _problems(pairs: list) -> list:
    found = []
    for c, r in pairs:
        argv = " ".join(c["argv"])
        last = (r["stderr"].strip().splitlines() or [""])[-1]
        if r["rc"] not in (1, 2) or "Traceback" in r["stderr"]:
            found.append(f"{argv}: exit {r['rc']}\n{r['stderr'][-600:]}")
        elif not (last.startswith(f"quadjax {c['argv'][0]}: error: ") or "error:" in last):
            found.append(f"{argv}: no one-line error: {r['stderr']!r}")
        elif r["wall_s"] > REFUSAL_S:
            found.append(f"{argv}: refused after {r['wall_s']:.1f} s")
        elif not r["unchanged"]:
            found.append(f"{argv}: left {c['out']} ({c['state']}) changed")
    return found


def _draw(count: int, seed: int) -> list:
    """About ``count`` cases, a share for each command, as hypothesis draws them, example
    after example (its search for boundaries and variety, not one minimal list). They run
    afterwards in one process, so a finding is reported as the drawn case, unshrunk."""
    drawn = []
    for command in sorted(COMMANDS):

        @settings(max_examples=max(1, count // len(COMMANDS)), deadline=None, database=None,
                  derandomize=True, suppress_health_check=list(HealthCheck))  # fmt: skip
        @given(case(command), st.just(seed))
        def collect(c, _seed):
            drawn.append(c)

        collect()
    return drawn


def _fuzz(tmp_path_factory, count: int, seed: int):
    batch = _draw(count, seed)
    problems = _problems(_run(batch, tmp_path_factory.mktemp(f"fuzz{seed}")))
    assert not problems, f"{len(problems)} of {len(batch)}:\n" + "\n".join(problems[:8])


@pytest.mark.xdist_group("fuzz")
def test_fuzzed_bad_command_lines_are_refused_cleanly_and_leave_the_folder(tmp_path_factory):
    _fuzz(tmp_path_factory, SMALL, 0)


@pytest.mark.slow
def test_fuzzed_bad_command_lines_many(tmp_path_factory):
    _fuzz(tmp_path_factory, LARGE, 1)


def test_the_fuzzer_draws_every_command_and_folder_state():
    """The strategy reaches every command, every folder state, and both with and without
    --force, in the default suite's draw."""
    drawn = _draw(SMALL, 0)
    assert {c["argv"][0] for c in drawn} == set(COMMANDS)
    assert {(c["state"], c["force"]) for c in drawn} == {
        (s, f) for s in ("absent", "empty", "results") for f in (False, True)
    }
    assert len({tuple(c["argv"]) for c in drawn}) > SMALL * 0.8  # varied, not one case
