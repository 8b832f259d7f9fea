"""benchmarks/learning_curves.py at toy size: it reads curves back from the MCAP logs and tells
identical runs from different ones."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "learning_curves.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=240)


def test_curves_are_identical_for_the_same_code_and_seed_and_differ_across_seeds(tmp_path):
    common = ("--config", "vmas-maddpg", "--episodes", "240", "--batch-size", "32")
    for name, seeds in (("a", ["0", "1"]), ("b", ["0", "1"])):
        proc = _run(*common, "--seeds", *seeds, "--out", str(tmp_path / f"{name}.json"))
        assert proc.returncode == 0, proc.stderr[-3000:]
    a = json.loads((tmp_path / "a.json").read_text())
    assert [len(r["rewards"]) for r in a["runs"]] == [240, 240]  # every episode read back from the log
    assert a["runs"][0]["rewards"] != a["runs"][1]["rewards"]
    same = _run("--compare", str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--block", "60",
                "--plot", str(tmp_path / "curves.png"), "--out", str(tmp_path / "cmp.json"))
    assert same.returncode == 0, same.stderr[-3000:]
    cmp = json.loads((tmp_path / "cmp.json").read_text())
    assert cmp["all_identical"] and [r["seed"] for r in cmp["rows"]] == [0, 1]
    assert (tmp_path / "curves.png").stat().st_size > 0
    # a run with one episode reward changed is told apart
    b = json.loads((tmp_path / "b.json").read_text())
    b["runs"][1]["rewards"][100] += 1e-6
    (tmp_path / "b2.json").write_text(json.dumps(b))
    diff = _run("--compare", str(tmp_path / "a.json"), str(tmp_path / "b2.json"), "--out", str(tmp_path / "cmp3.json"))
    rows = json.loads((tmp_path / "cmp3.json").read_text())["rows"]
    assert diff.returncode == 0 and rows[0]["identical"] and not rows[1]["identical"]
    assert rows[1]["max_abs_episode_diff"] > 0
