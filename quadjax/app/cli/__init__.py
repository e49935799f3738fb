"""Command line: ``quadjax simulate | sweep | tune | compare | worst-case | sensitivity |
failure-prob | battery | vehicle``.

Bad input is reported as one line on stderr with exit status 2, before anything is
compiled: the library's :class:`~quadjax._base.validation.ValidationError` names a field, and
this module names the flag that set it. Results are written atomically and never into a
folder that already holds results unless ``--force``. The CLI is headless: it draws its
figures with matplotlib's Agg backend.
"""

from __future__ import annotations

import contextlib
import os
import sys

from quadjax._base import compiling, files
from quadjax._base.validation import ValidationError
from quadjax.analysis import (
    distributed,
)
from quadjax.app.cli.analyses import cmd_failure_prob, cmd_sensitivity, cmd_worst_case
from quadjax.app.cli.commands import (
    cmd_battery,
    cmd_compare,
    cmd_simulate,
    cmd_sweep,
    cmd_tune,
    cmd_vehicle,
)
from quadjax.app.cli.parser import build_parser, flag_message, flags_of
from quadjax.app.cli.runtime import (
    compilation_cache,
    expose_cpu_cores,
    freeze_heap,
    gradient_loops_flag,
    whole_loops_pay,
)

COMMANDS = {
    "simulate": cmd_simulate, "sweep": cmd_sweep, "tune": cmd_tune, "compare": cmd_compare,
    "battery": cmd_battery, "worst-case": cmd_worst_case, "sensitivity": cmd_sensitivity,
    "failure-prob": cmd_failure_prob, "vehicle": cmd_vehicle,
}  # fmt: skip


def main(argv=None) -> int:
    parser = build_parser()
    own_process = argv is None  # the command line's: it exits when main returns
    argv = sys.argv[1:] if own_process else list(argv)
    a = parser.parse_args(argv)
    a.argv, a.own_process = argv, own_process
    if a.command in ("sweep", "tune", "compare", "worst-case", "sensitivity", "failure-prob"):
        expose_cpu_cores()
    if whole_loops_pay(a):
        compiling.whole_loops()
    elif (flag := gradient_loops_flag(a)) is not None:
        compiling.whole_loops(flag)
    os.environ.setdefault("MPLBACKEND", "Agg")  # headless figures
    compilation_cache()
    flags = flags_of(parser.commands[a.command])
    a.folder, a.at_exit = None, None  # the command's RunFolder, and what to say once it is left
    try:
        with contextlib.ExitStack() as a.stack:  # what a command holds (its folder's lock)
            if a.command == "sweep":  # before JAX's first computation
                if not distributed.initialize_from_env() and a.cluster:
                    distributed.initialize_cluster()
            try:
                rc = COMMANDS[a.command](a)
                if rc == 0 and a.folder is not None:
                    a.folder.finish()  # its results stay (forced: swapped in) as it is left
            finally:
                freeze_heap(a)
        if a.at_exit is not None:
            a.at_exit()
        return rc
    except ValidationError as e:
        sys.stderr.write(f"quadjax {a.command}: error: {flag_message(e, flags)}\n")
        return 2
    except files.WriteError as e:  # disk full, file too large: nothing partial was left
        sys.stderr.write(f"quadjax {a.command}: error: {e.strerror}\n")
        return 1
    except files.NonFiniteError as e:  # a result JSON cannot hold; nothing was written
        sys.stderr.write(f"quadjax {a.command}: error: {e}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write(f"quadjax {a.command}: interrupted\n")
        return 130
