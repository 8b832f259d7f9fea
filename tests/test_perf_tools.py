"""tools/perf at toy size (keeps the profiling aids running against the current package)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "perf" / "step_costs.py"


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


def test_bit_identity_runs_are_deterministic_and_a_change_is_caught(tmp_path, capsys):
    """tools/perf/bit_identity.py at toy size: the same checkout twice gives equal files (rc 0);
    a parameter changed by one ulp is reported (rc 1); bad arguments give rc 2."""
    sys.path.insert(0, str(SCRIPT.parent))
    import bit_identity
    import torch

    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    runs = ["--runs", "mpe2_m3ddpg", "vmas_maddpg_equal_work", "--scale", "0.3"]
    assert bit_identity.main(["--out", str(a), *runs]) == 0
    assert bit_identity.main(["--out", str(b), *runs]) == 0
    assert bit_identity.main(["--compare", str(a), str(b)]) == 0
    data = torch.load(b, weights_only=False)
    name = next(iter(data["mpe2_m3ddpg"]["params"]))
    p = data["mpe2_m3ddpg"]["params"][name]
    p.view(-1)[0] = torch.nextafter(p.view(-1)[0], torch.tensor(float("inf"), dtype=p.dtype))
    torch.save(data, b)
    capsys.readouterr()
    assert bit_identity.main(["--compare", str(a), str(b)]) == 1
    lines = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines()}
    assert "parameters equal: False" in lines["mpe2_m3ddpg"] and "parameters equal: True" in lines["vmas_maddpg_equal_work"]
    assert bit_identity.main([]) == 2 and bit_identity.main(["--out", str(a), "--scale", "0"]) == 2
