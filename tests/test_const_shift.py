"""benchmarks/const_shift.py on a toy store: its pass under b is the grid's own test (equal to the
store's row), its pass under b̄ uses one fixed b in every state, and the state adversaries are left as
they were."""

from __future__ import annotations

import json

import pytest
import torch

from conftest import load_benchmark
from torchrl_mgspa.bench import PROFILES, build_grid, run_jobs
from torchrl_mgspa.modules.adversary import StateAdversary

TOY_TRAIN = {"episodes": 3, "warmup_frames": 50, "batch_size": 16, "iterations": 1, "frames_per_update": 25,
             "hidden": 16, "buffer_size": 2_000}


@pytest.mark.slow
def test_const_shift_reproduces_the_store_row_and_holds_b_fixed(tmp_path, monkeypatch):
    out = tmp_path / "store"
    jobs = build_grid(PROFILES["core"], out, scenarios=["cn"], algos=["rmaac-linear", "maddpg"], seeds=1,
                      conditions=["clean", "trained"], train_overrides=TOY_TRAIN, eval_episodes=4, history=0,
                      ablations={})
    run_jobs(jobs, out, log=None)
    mod = load_benchmark("const_shift")
    original = StateAdversary.perturbation
    passes: list[torch.Tensor] = []  # every b the state adversaries gave, one tensor per evaluate call

    def spy(run, **kwargs):
        current, bs = StateAdversary.perturbation, []

        def capture(self, s, *, generator=None):
            b = current(self, s, generator=generator)
            bs.append(b.reshape(-1, *b.shape[-2:]))
            return b

        StateAdversary.perturbation = capture
        try:
            return real_evaluate(run, **kwargs)
        finally:
            StateAdversary.perturbation = current
            passes.append(torch.cat(bs))

    real_evaluate = mod.evaluate
    monkeypatch.setattr(mod, "evaluate", spy)
    rows = [mod.probe(out, "cn", m, 0) for m in ("rmaac-linear", "maddpg")]
    assert StateAdversary.perturbation is original and len(passes) == 4
    for r, (under_b, under_mean) in zip(rows, (passes[0:2], passes[2:4])):
        t, b = r["teams"]["agent"], r["b"]["agent"]
        assert t["under_b"] == t["store_row"]  # the grid's own test, replayed
        assert 0.0 <= b["saturated_share"] <= 1.0 and 0.0 <= b["sign_constancy"] <= 1.0
        assert b["max_abs_b"] <= 0.5 + 1e-6 and b["steps"] == under_b.shape[0]
        # The second pass gives one fixed b in every state: the first pass's mean.
        assert torch.equal(under_mean, under_mean[:1].expand_as(under_mean))
        assert torch.allclose(under_mean[0], under_b.mean(0))
    # The command line writes its record with the machine, the command and the package commit.
    monkeypatch.setattr("sys.argv", ["const_shift.py", "--store", str(out), "--scenarios", "cn",
                                     "--out", str(tmp_path / "rec.json")])
    mod.main()
    rec = json.loads((tmp_path / "rec.json").read_text())
    assert set(rec) == {"machine", "command", "commit", "rows"} and len(rec["rows"]) == 2
