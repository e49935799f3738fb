"""Reading XLA's optimised HLO text (``compiled.as_text()``) for the benchmarks that count
what a compiled program runs: its computations by name, and an instruction's operation.
No JAX here, so a script can import it before it sets its XLA flags."""

from __future__ import annotations

import re

_HEAD = re.compile(r"^(ENTRY )?%?([\w.\-]+) .*\{$")
_OP = re.compile(r"=\s+(?:\([^=]*\)|\S+)\s+([\w\-]+)\(")


def computations(hlo: str) -> tuple[dict, str | None]:
    """``(bodies, entry)``: each computation's instruction lines by its name (without the
    ``%``), and the entry computation's name."""
    bodies, cur, entry = {}, None, None
    for line in hlo.splitlines():
        head = _HEAD.match(line)
        if head:
            cur = bodies.setdefault(head.group(2), [])
            entry = head.group(2) if head.group(1) else entry
        elif cur is not None and line.startswith("  "):
            cur.append(line)
    return bodies, entry


def op(line: str) -> str | None:
    """The operation of one instruction line (``fusion``, ``copy``, ...), or None."""
    found = _OP.search(line)
    return found.group(1) if found else None
