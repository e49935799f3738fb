"""Helpers shared by the tests."""

from __future__ import annotations

import contextlib
import io
from types import SimpleNamespace


def run_cli(*args) -> SimpleNamespace:
    """``quadjax <args>`` in this process (its compiled flights are shared with the other
    tests): the exit status, stdout and stderr, as ``subprocess.run`` gives them."""
    from quadjax.app.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as e:  # argparse's errors and --help
            code = e.code if isinstance(e.code, int) else 1
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())
