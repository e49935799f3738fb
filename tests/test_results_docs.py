"""docs/results.md shows exactly what ``benchmarks/make_results.py`` renders from the
stored results files, each table with the commit its numbers came from: the docs cannot
drift from the results, and no table is left without its block."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _make_results():
    spec = importlib.util.spec_from_file_location(
        "make_results", ROOT / "benchmarks" / "make_results.py"
    )
    mod = importlib.util.module_from_spec(spec)  # pyright: ignore[reportArgumentType]
    sys.modules["make_results"] = mod  # its dataclass looks its module up
    spec.loader.exec_module(mod)  # pyright: ignore[reportOptionalMemberAccess]
    return mod


def test_every_table_of_results_md_is_rendered_from_its_results_files():
    mr = _make_results()
    doc = (ROOT / "docs" / "results.md").read_text()
    assert mr.rewrite(doc, list(mr.TABLES)) == doc, (
        "docs/results.md differs from its results files: run python benchmarks/make_results.py --render"
    )
    blocks = re.findall(r"<!-- table:([\w-]+) -->", doc)
    assert sorted(blocks) == sorted(mr.TABLES)
    # every markdown table of the page sits in a block
    outside = re.sub(r"<!-- table:.*?<!-- /table:[\w-]+ -->", "", doc, flags=re.S)
    assert not [ln for ln in outside.splitlines() if ln.startswith("|---")]


def test_each_table_says_the_commit_it_came_from():
    mr = _make_results()
    for name in mr.TABLES:
        line = mr.block(name).splitlines()[-1]
        assert re.match(r"\*Measured at commit [0-9a-f]{7}", line), (name, line)
