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
    for mode, n in (("kernels", 8), ("vjp", 2), ("vmas", 8)):
        proc = subprocess.run([sys.executable, str(MICRO), mode, "--blocks", "1", "--per", "1", "--json"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-3000:]
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        assert r["mode"] == mode and len(r["results"]) == n
        assert all(v["median_us"] > 0 and v["min_us"] <= v["median_us"] for v in r["results"].values())
    bad = subprocess.run([sys.executable, str(MICRO), "vjp", "--blocks", "0"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--blocks and --per must be >= 1" in bad.stderr


def test_switches_time_both_variants_of_every_mode(capsys):
    """benchmarks/switches.py at toy size, in this process: both variants of each switch are timed,
    and every switch is put back afterwards (the module-level hooks it flips)."""
    sys.path.insert(0, str(SCRIPT.parent))
    import switches

    import torchrl_mgspa.objectives.common as common
    import torchrl_mgspa.objectives.rmaac as rmaac
    from torchrl_mgspa.modules.critics import CentralisedCritic

    real = common.direct_actor_keys
    real_adv = rmaac._direct_adversary
    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    import torchrl_mgspa.modules.actors as actors

    real_plan, real_activate = FusedMultiAgentMLP._relu_linears, actors._activate
    real_critic = (CentralisedCritic.forward, CentralisedCritic.own_slot_static, CentralisedCritic.forward_with_own_slots)
    real_net = (FusedMultiAgentMLP.first_layer_own_slots, FusedMultiAgentMLP.relu_pass, FusedMultiAgentMLP.certify_affine)
    real_rmaac = (rmaac.RMAACLoss.loss_actor_and_adversary, rmaac.RMAACLoss.loss_adversary)
    for mode, extra in (("direct-actor", []), ("vmas-step", []), ("vmas-rng", []), ("shared-row", []),
                        ("own-slots", []), ("direct-adversary", []), ("relu-plan", []),
                        ("packed-storage", ["--fill", "3000"]), ("records", []), ("traj-ids", []),
                        ("aliases", ["--fill", "3000"]), ("vs-plain", []), ("inplace-act", []), ("own-slot-add", []),
                        ("own-slot-inplace", []), ("diagnostics", []), ("relu-min-abs", []),
                        ("m3ddpg-own-slot-add", [])):
        assert switches.main([mode, "--blocks", "1", "--per", "1", "--json", *extra]) == 0
        r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert r["mode"] == mode and len(r["results"]) == 2
        assert all(v["median_us"] > 0 for v in r["results"].values())
    assert common.direct_actor_keys is real and rmaac._direct_adversary is real_adv
    assert FusedMultiAgentMLP._relu_linears is real_plan and actors._activate is real_activate
    assert (CentralisedCritic.forward, CentralisedCritic.own_slot_static,
            CentralisedCritic.forward_with_own_slots) == real_critic
    assert (FusedMultiAgentMLP.first_layer_own_slots, FusedMultiAgentMLP.relu_pass,
            FusedMultiAgentMLP.certify_affine) == real_net
    assert (rmaac.RMAACLoss.loss_actor_and_adversary, rmaac.RMAACLoss.loss_adversary) == real_rmaac
    assert switches.main(["aliases", "--fill", "0"]) == 2


def test_bit_identity_runs_are_deterministic_and_a_change_is_caught(tmp_path, capsys):
    """benchmarks/bit_identity.py at toy size: the same checkout twice gives equal files (rc 0);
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
