"""benchmarks/step_costs.py at toy size (keeps the profiling aid from rotting)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "step_costs.py"


def test_step_costs_times_every_part_of_a_round():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--workload", "W3", "--algo", "maddpg", "--batch-size", "32",
                           "--repeats", "4", "--json"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    parts = ("collect_batch", "sample", "critic_step", "actor_step", "actor_step_fresh", "soft_update", "round")
    assert all(r[k] > 0 for k in parts), r
    # the timed round is a whole W3 round: one critic step and 20 actor steps
    assert r["optimizer_steps_per_round"] == {"critic": 1, "actor": 20}
    bad = subprocess.run([sys.executable, str(SCRIPT), "--workload", "W3", "--repeats", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--repeats and --batch-size must be >= 1" in bad.stderr


def test_plain_round_reference_runs_and_refuses_bad_sizes():
    sys.path.insert(0, str(SCRIPT.parent))
    import plain_round

    assert plain_round.plain_round_ms(batch_size=8, repeats=3) > 0
    bad = subprocess.run([sys.executable, str(SCRIPT.parent / "plain_round.py"), "--batch-size", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--batch-size and --repeats must be >= 1" in bad.stderr


def test_step_costs_overrides_are_validated_by_trainconfig():
    bad = subprocess.run([sys.executable, str(SCRIPT), "--workload", "W3", "--batch-size", "8", "--repeats", "1",
                          "--set", "actor_reg=-1"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "actor_reg must be a finite number >= 0" in bad.stderr


MICRO = Path(__file__).resolve().parents[1] / "benchmarks" / "micro_costs.py"


def test_micro_costs_times_every_variant_and_refuses_bad_sizes():
    for mode, n in (("kernels", 6), ("vjp", 2), ("vmas", 5)):
        proc = subprocess.run([sys.executable, str(MICRO), mode, "--blocks", "1", "--per", "1", "--json"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-3000:]
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        assert r["mode"] == mode and len(r["results"]) == n
        assert all(v["median_us"] > 0 and v["min_us"] <= v["median_us"] for v in r["results"].values())
    bad = subprocess.run([sys.executable, str(MICRO), "vjp", "--blocks", "0"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--blocks and --per must be >= 1" in bad.stderr
