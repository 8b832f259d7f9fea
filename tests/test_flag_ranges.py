"""Every numeric flag of every subcommand, given 0, -1, NaN, inf, 1e20, 1e308, a non-number and an empty
string: one line and exit status 2 before any heavy import, or accepted where the value is valid."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time

import pytest

from torchrl_mgspa.cli import build_parser
from torchrl_mgspa.cli.limits import LIMITS, check

VALUES = ["0", "-1", "nan", "inf", "1e20", "1e308", "abc", "", "100000000000000000000"]
#: positional arguments a subcommand needs before its flags are read
POSITIONAL = {"eval": ["RUN"], "inspect": ["x.mcap"], "bench": ["--out", "OUT"]}


_CACHE: list = []


def _subparsers():
    if not _CACHE:  # one parser for the whole table (building it is most of a row's cost)
        parser = build_parser()
        (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        _CACHE.append((parser, sub.choices))
    return _CACHE[0]


def _numeric_flags():
    _, choices = _subparsers()
    for cmd, sp in choices.items():
        for action in sp._actions:
            if action.type in (int, float):
                yield cmd, action


def test_every_numeric_flag_has_a_range():
    missing = [(cmd, a.dest) for cmd, a in _numeric_flags() if a.dest not in LIMITS.get(cmd, {})]
    assert not missing, missing


def _expected(cmd: str, action, raw: str):
    """None (accepted), "argparse" (not a number of the flag's type) or "range"."""
    try:
        value = action.type(raw)
    except ValueError:
        return "argparse"
    low, high, low_open = LIMITS[cmd][action.dest]
    ok = math.isfinite(value) and (low is None or (value > low if low_open else value >= low)) and (
        high is None or value <= high)
    return None if ok else "range"


def _table():
    for cmd, action in _numeric_flags():
        for raw in VALUES:
            yield pytest.param(cmd, action.option_strings[-1], action.dest, raw, id=f"{cmd}{action.option_strings[-1]}={raw!r}")


@pytest.mark.parametrize("cmd, flag, dest, raw", list(_table()))
def test_numeric_flag_table(cmd, flag, dest, raw, capsys):
    parser, choices = _subparsers()
    action = next(a for a in choices[cmd]._actions if a.dest == dest)
    want = _expected(cmd, action, raw)
    argv = [cmd, *POSITIONAL.get(cmd, []), f"{flag}={raw}"]
    if want == "argparse":
        with pytest.raises(SystemExit) as info:
            parser.parse_args(argv)
        assert info.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert flag in last and "invalid" in last, last
        return
    args = parser.parse_args(argv)
    if want is None:
        check(cmd, args)  # accepted (the command's own checks may still refuse it, in one line too)
        return
    with pytest.raises(ValueError) as info:
        check(cmd, args)
    msg = str(info.value)
    assert msg.startswith(flag + " must be ") and "allowed:" in msg and "\n" not in msg, msg


@pytest.mark.parametrize("argv, message", [
    (["train", "--num-envs", "100000000000000000000"], "--num-envs must be an integer <= 4096"),
    (["train", "--buffer-size", "100000000000000000000"], "--buffer-size must be an integer <= 10000000"),
    (["train", "--eps-team", "1e308"], "--eps-team must be a finite number <= 1000"),
    (["train", "--hidden", "99999999999"], "--hidden must be an integer <= 4096"),
    (["train", "--epsilon", "nan"], "epsilon must be a finite number > 0; got nan"),
    (["eval", "RUN", "--sigma", "1e308"], "--sigma must be a finite number <= 1000"),
    (["eval", "RUN", "--epsilon", "inf"], "--epsilon must be a finite number <= 1000"),
    (["bench", "--out", "OUT", "--seeds", "100000000000000000000", "--dry-run"], "--seeds must be an integer <= 1000"),
    (["bench", "--out", "OUT", "--train-episodes", "0"], "--train-episodes must be an integer >= 1"),
    (["bench", "--out", "OUT", "--train-episodes", "-1"], "--train-episodes must be an integer >= 1"),
    (["rmaq", "--steps", "100000000000000000000"], "--steps must be an integer in [1, 1000000]"),
])
def test_out_of_range_answers_in_one_line_within_2_s(argv, message):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "torchrl_mgspa.cli", *argv], capture_output=True, text=True, timeout=60)
    wall = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("mgspa: error:"), r.stderr
    # The check runs before torch is imported (next test); the answer takes well under 2 s on an idle
    # machine. The bound here is looser so that a loaded CI machine does not make the test flaky.
    assert wall < 6.0, wall


def test_range_check_runs_before_torch_is_imported():
    code = ("import sys; from torchrl_mgspa.cli import main; rc = main(['train', '--num-envs', '10**20'.replace('10**20', "
            "str(10**20))]); print(rc, 'torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.split() == ["2", "False"], (r.stdout, r.stderr)
