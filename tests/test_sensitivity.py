"""benchmarks/sensitivity.py on a toy store: it replays the grid's clean test (equal to the store's
row), and its measures behave as their definitions say: a policy that ignores its observation has no
spread and is not moved by any attack."""

from __future__ import annotations

import json

import pytest
import torch

from conftest import load_benchmark
from torchrl_mgspa.bench import PROFILES, build_grid, run_jobs

TOY_TRAIN = {"episodes": 3, "warmup_frames": 50, "batch_size": 16, "iterations": 1, "frames_per_update": 25,
             "hidden": 16, "buffer_size": 2_000}


@pytest.mark.slow
def test_sensitivity_replays_the_clean_row_and_a_blind_policy_does_not_move(tmp_path, monkeypatch):
    out = tmp_path / "store"
    jobs = build_grid(PROFILES["core"], out, scenarios=["cn"], algos=["maddpg"], seeds=1, conditions=["clean"],
                      train_overrides=TOY_TRAIN, eval_episodes=4, history=0, ablations={})
    run_jobs(jobs, out, log=None)
    mod = load_benchmark("sensitivity")
    t = mod.probe(out, "cn", "maddpg", 0)["teams"]["agent"]
    assert t["clean_reward"] == t["store_row"]  # the grid's own clean test, replayed
    assert t["states"] == 4 * 25 and 0 <= t["mean_abs_action"] <= 1
    assert 0 < t["random_change"] and 0 < t["spread"]
    assert t["mad_change"] > t["random_change"]  # the attack maximises the change that random noise only samples
    # A policy blind to its observation: every first-layer weight zero. Nothing can move it.
    real_load = mod.load_run

    def blind(run_dir):
        run = real_load(run_dir)
        with torch.no_grad():
            first = [p for name, p in run.parts.actors["agent"].named_parameters() if name.endswith("params.0.weight")]
            assert len(first) == 1
            first[0].zero_()
        return run

    monkeypatch.setattr(mod, "load_run", blind)
    b = mod.probe(out, "cn", "maddpg", 0)["teams"]["agent"]
    assert b["spread"] == pytest.approx(0, abs=1e-6) and b["mad_change"] == pytest.approx(0, abs=1e-6)
    monkeypatch.setattr(mod, "load_run", real_load)
    monkeypatch.setattr("sys.argv", ["sensitivity.py", "--store", str(out), "--scenarios", "cn",
                                     "--out", str(tmp_path / "rec.json")])
    mod.main()
    rec = json.loads((tmp_path / "rec.json").read_text())
    assert set(rec) == {"machine", "command", "commit", "rows"} and len(rec["rows"]) == 1
    assert rec["rows"][0]["teams"]["agent"] == t  # the same computation, replayed
