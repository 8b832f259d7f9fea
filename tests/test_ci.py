""".ci/run runs every test marked ``numerics`` a second time, under ATEN_CPU_CAPABILITY=default."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_numerics_pass_of_ci_lists_every_file_with_a_numerics_test():
    script = (ROOT / ".ci" / "run").read_text().replace("\\\n", " ")
    runs = [shlex.split(line) for line in script.splitlines() if "-m numerics" in line]
    assert len(runs) == 1 and runs[0][0] == "ATEN_CPU_CAPABILITY=default", runs
    listed = {a for a in runs[0] if a.startswith("tests/")}
    marked = {f"tests/{p.name}" for p in (ROOT / "tests").glob("test_*.py")
              if re.search(r"pytest\.mark\.numerics", p.read_text())}
    assert marked and marked == listed, (sorted(marked - listed), sorted(listed - marked))
    assert "numerics:" in (ROOT / "pyproject.toml").read_text()  # the marker is registered
