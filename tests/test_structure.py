"""The structure rules of tests/structure.py hold for the package (sizes, circles, layers).

``KNOWN`` lists the violations still open, by rule; a fixed one must leave the list (the test fails on
a stale entry too), so the list only shrinks.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from structure import report

ROOT = Path(__file__).resolve().parents[1] / "evperiscope"

KNOWN: dict[str, set[str]] = {
    "functions over the line limit": set(),
    "import circles": set(),
    "layer violations": set(),
    "modules over the line limit": set(),
}


def _strip_lines(item: str) -> str:
    """A violation without its line figures (``path`` or ``path function``), stable across unrelated edits."""
    return re.sub(r":\d+ ", " ", item).split(": ")[0]


@pytest.fixture(scope="module")
def found() -> dict[str, list[str]]:
    return report(ROOT)


@pytest.mark.parametrize("rule", sorted(KNOWN))
def test_rule_holds_except_known(found, rule):
    got = {_strip_lines(i) for i in found[rule]}
    new = sorted(got - KNOWN[rule])
    stale = sorted(KNOWN[rule] - got)
    assert not new, f"{rule}: new violations {new}"
    assert not stale, f"{rule}: fixed, remove from KNOWN: {stale}"


def test_checker_sees_a_violation(tmp_path):
    """The checker is not blind: a long function, a circle and a core module importing rerun are found."""
    pkg = tmp_path / "evperiscope"
    (pkg / "io").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "io" / "__init__.py").write_text("")
    (pkg / "io" / "a.py").write_text("from . import b\n\ndef f():\n" + "    x = 1\n" * 90)
    (pkg / "io" / "b.py").write_text("import rerun\n\ndef g():\n    from . import a\n")
    got = report(pkg)
    assert any("f: 91 lines" in i for i in got["functions over the line limit"])
    assert got["import circles"] == ["evperiscope.io.a <-> evperiscope.io.b"]
    assert any("never imports a viewer" in i for i in got["layer violations"])


def test_core_imports_no_viewer():
    """Importing the run loop, the pipeline, control and every reader loads neither rerun nor viser."""
    code = ("import sys, evperiscope.runtime, evperiscope.pipeline, evperiscope.control.mission, "
            "evperiscope.io, evperiscope.sim.simulator; "
            "bad = [m for m in ('rerun', 'viser') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT.parent)
    assert proc.returncode == 0, proc.stdout + proc.stderr
