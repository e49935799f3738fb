"""Runs many command lines in one process, as the fuzzer of ``tests/test_fuzz.py`` draws
them, and records what a user would see of each: the exit status, stderr, the wall time
and whether the ``--out`` folder (and the folder around it) changed.

``python tests/fuzz_driver.py CASES.json RESULTS.json``; each case is ``{"argv": [...],
"out": PATH or null, "state": "absent" | "empty" | "results"}``. One process for all the
cases: JAX is imported once, so a refusal costs milliseconds, not a new interpreter.
An exception that escapes ``main`` is recorded as a traceback, which is a finding.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import time
import traceback
from pathlib import Path


def tree(folder: Path) -> dict:
    """Every path under ``folder`` with its bytes (None for a folder); None if absent."""
    if not folder.exists():
        return None  # type: ignore[return-value]
    return {
        str(p.relative_to(folder)): (None if p.is_dir() else p.read_bytes().hex())
        for p in sorted(folder.rglob("*"))
    }


def prepare(out: Path, state: str):
    """The folder a case starts from: absent, empty, or holding a finished run's results."""
    if state == "absent":
        return
    out.mkdir(parents=True, exist_ok=True)
    if state == "results":
        (out / "run.json").write_text('{"command": "simulate", "fields": {}}\n')
        (out / "summary.json").write_text('{"earlier": true}\n')


def run(case: dict) -> dict:
    from quadjax.app.cli import main

    out = Path(case["out"]) if case["out"] else None
    if out is not None:
        prepare(out, case["state"])
    before = (tree(out), tree(out.parent)) if out is not None else None
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(case["argv"])
        except SystemExit as e:  # argparse's refusals
            rc = e.code if isinstance(e.code, int) else 2
        except BaseException:  # noqa: BLE001 - the finding: a traceback reaches the user
            rc, tb = None, traceback.format_exc()
            err.write(tb)
    wall = time.perf_counter() - t0
    after = (tree(out), tree(out.parent)) if out is not None else None
    return {"rc": rc, "stderr": err.getvalue(), "wall_s": wall, "unchanged": before == after}


def main_(cases_path, results_path):
    cases = json.loads(Path(cases_path).read_text())
    results = [run(c) for c in cases]
    Path(results_path).write_text(json.dumps(results))


if __name__ == "__main__":
    main_(*sys.argv[1:3])
