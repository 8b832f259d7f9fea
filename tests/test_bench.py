"""mgspa bench: the grid end to end at toy size, resume, failure isolation, the Ray path (fake ray)."""

from __future__ import annotations

import csv
import importlib.machinery
import json
import math
import sys
import types
from pathlib import Path

import pytest

from torchrl_mgspa.bench import PROFILES, build_grid, run_jobs
from torchrl_mgspa.bench.grid import CONDITIONS, Job
from torchrl_mgspa.bench.results import aggregate, collect_rows, report_markdown
from torchrl_mgspa.cli import main

TOY = ["--scenarios", "cn", "--algos", "rmaac-linear,maddpg", "--train-episodes", "2", "--eval-episodes", "2",
       "--conditions", "clean,trained,f4", "--history", "0"]


def _toy_jobs(out, **kw):
    args = dict(scenarios=["cn"], algos=["maddpg"], conditions=["clean"], train_overrides={"episodes": 2},
                eval_episodes=1, history=0)
    args.update(kw)
    return build_grid(PROFILES["quick"], out, **args)


def test_bench_end_to_end_rows_logs_and_resume(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["bench", "--profile", "quick", *TOY, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["status"] == {"ok": 8}  # 2 trainings + 2 methods x 3 conditions
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 6
    assert {(r["method"], r["condition"]) for r in rows} == {
        (m, c) for m in ("rmaac-linear", "maddpg") for c in ("clean", "trained", "f4")}
    for r in rows:
        assert r["episodes"] == 2 and r["config"]["episodes"] == 2 and r["versions"]["torchrl"]
        assert (out / r["train_log"]).is_file() and (out / r["eval_log"]).is_file()  # relative to the store
    # MADDPG has no state adversaries: its "trained" attack came from the RMAAC-linear run.
    ma = next(r for r in rows if r["method"] == "maddpg" and r["condition"] == "trained")
    assert ma["adversary_from"].endswith("rmaac-linear-s0")
    with (out / "results.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 6
    report = (out / "report.md").read_text()
    assert "One seed only: no confidence interval" in report and "±" not in report

    # Rerun: nothing is redone (job records untouched).
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "jobs").iterdir()}
    assert main(["bench", "--profile", "quick", *TOY, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["status"] == {"cached": 8}
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (out / "jobs").iterdir()}


def test_failing_job_is_recorded_and_others_go_on(tmp_path):
    out = tmp_path / "b"
    jobs = _toy_jobs(out)
    bad_train = Job(id="train__cn__bad__s0", kind="train", scenario="cn", variant="maddpg", seed=0,
                    run_dir=str(out / "runs" / "bad"), train={"algo": "maddpg", "scenario": "cn", "lr": -1.0})
    bad_eval = Job(id="eval__cn__bad__s0__clean", kind="eval", scenario="cn", variant="maddpg", seed=0,
                   run_dir=bad_train.run_dir, condition=CONDITIONS["clean"].to_dict(), episodes=1,
                   needs=[bad_train.id])
    lines = []
    recs = run_jobs([bad_train, *jobs, bad_eval], out, log=lines.append)
    assert recs["train__cn__bad__s0"]["status"] == "error" and "lr must be" in recs["train__cn__bad__s0"]["error"]
    assert recs["eval__cn__bad__s0__clean"]["status"] == "skipped"
    assert all(recs[j.id]["status"] == "ok" for j in jobs)
    assert all(recs[j.id]["cpu_s"] > 0 for j in jobs)  # each record has its job's CPU time beside its wall time
    rows, failures = collect_rows(out)
    assert len(rows) == 1 and {f["id"] for f in failures} == {bad_train.id, bad_eval.id}
    assert "lr must be" in report_markdown(out, rows, failures)
    assert any("error train__cn__bad__s0" in line for line in lines)


def test_local_process_pool(tmp_path):
    out = tmp_path / "b"
    jobs = [j for j in _toy_jobs(out, algos=["maddpg", "m3ddpg"]) if j.kind == "train"]
    recs = run_jobs(jobs, out, workers=2, log=None)
    assert [recs[j.id]["status"] for j in jobs] == ["ok", "ok"]
    assert all((out / "jobs" / f"{j.id}.json").is_file() for j in jobs)


def _fake_ray(calls):
    mod = types.ModuleType("ray")
    # torchrl probes importlib.util.find_spec("ray") when its modules are first imported, which
    # raises on a module without a spec: give the fake one, so the test does not depend on whether
    # an earlier test in the same worker imported torchrl already.
    mod.__spec__ = importlib.machinery.ModuleSpec("ray", loader=None)
    state = {"init": False}

    class Ref:
        def __init__(self, fn, args):
            self.fn, self.args = fn, args

    def init(address=None, **kw):
        calls.append(("init", address))
        state["init"] = True

    def remote(**opts):
        calls.append(("remote", opts))

        def wrap(fn):
            return types.SimpleNamespace(remote=lambda *a: Ref(fn, a))

        return wrap

    def wait(refs, num_returns=1):
        return refs[:num_returns], refs[num_returns:]

    def get(ref):
        calls.append(("get", ref.args[0]["id"]))
        return ref.fn(*ref.args)

    mod.init, mod.remote, mod.wait, mod.get = init, remote, wait, get
    mod.is_initialized = lambda: state["init"]
    return mod


def test_ray_backend_with_a_fake_ray(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setitem(sys.modules, "ray", _fake_ray(calls))
    out = tmp_path / "b"
    jobs = _toy_jobs(out)
    recs = run_jobs(jobs, out, backend="ray", ray_address="ray://head:10001", log=None)
    assert all(recs[j.id]["status"] == "ok" for j in jobs)
    assert ("init", "ray://head:10001") in calls and ("remote", {"num_cpus": 1}) in calls
    # The training job's result is fetched before the evaluation that needs it is submitted.
    gets = [c[1] for c in calls if c[0] == "get"]
    assert gets == [j.id for j in jobs if j.kind == "train"] + [j.id for j in jobs if j.kind == "eval"]


def test_ray_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ValueError, match=r"pip install 'torchrl_mgspa\[ray\]'"):
        run_jobs(_toy_jobs(tmp_path), tmp_path, backend="ray")
    assert main(["bench", "--profile", "quick", *TOY, "--backend", "ray", "--out", str(tmp_path / "x")]) == 2


def test_grid_dependencies_and_profiles(tmp_path):
    jobs = build_grid(PROFILES["quick"], tmp_path, algos=["maddpg"], conditions=["trained", "clean"], history=4)
    by_id = {j.id: j for j in jobs}
    train_ids = [j.id for j in jobs if j.kind == "train"]
    # The RMAAC-linear attacker is trained although not a method of this grid; the ablation adds h=4.
    assert {"train__cn__rmaac-linear__s0", "train__cn__maddpg__s0", "train__cn__rmaac-linear@h4__s0"} <= set(train_ids)
    assert by_id["eval__cn__maddpg__s0__trained"].needs == ["train__cn__maddpg__s0", "train__cn__rmaac-linear__s0"]
    assert by_id["eval__cn__rmaac-linear@h4__s0__trained"].adversary_from is None  # its own adversaries
    assert by_id["train__cn__rmaac-linear@h4__s0"].train["history"] == 4
    # Every job comes after the training jobs it needs (the runner starts them in this order).
    pos = {j.id: i for i, j in enumerate(jobs)}
    assert all(pos[n] < pos[j.id] for j in jobs for n in j.needs)
    paper = build_grid(PROFILES["paper"], tmp_path)
    assert {j.train["episodes"] for j in paper if j.kind == "train"} == {10_000}
    assert {j.episodes for j in paper if j.kind == "eval"} == {400}
    # core: pp's best response has its own budget; a caller's override (--br-episodes) wins over both.
    core = {j.id: j for j in build_grid(PROFILES["core"], tmp_path, seeds=1, conditions=["best-response"])}
    assert core["eval__pp__maddpg__s0__best-response"].attack_options == {"max_episodes": 8000, "min_rounds": 800}
    assert core["eval__cn__maddpg__s0__best-response"].attack_options == {"max_episodes": 4000, "min_rounds": 400}
    over = build_grid(PROFILES["core"], tmp_path, seeds=1, conditions=["best-response"],
                      best_response={"max_episodes": 50})
    assert {j.attack_options["max_episodes"] for j in over if j.id.endswith("best-response")} == {50}
    with pytest.raises(ValueError, match="conditions"):
        build_grid(PROFILES["quick"], tmp_path, conditions=["nope"])
    with pytest.raises(ValueError, match="scenario"):
        build_grid(PROFILES["quick"], tmp_path, scenarios=["nowhere"])


def test_confidence_interval_over_seeds():
    from scipy import stats

    vals = [-10.0, -12.0, -11.5]
    rows = [{"scenario": "cn", "method": "maddpg", "condition": "clean", "team": "agent", "seed": i,
             "mean_reward": v, "var_reward": 1.0} for i, v in enumerate(vals)]
    a = aggregate(rows)[("cn", "maddpg", "clean", "agent")]
    lo, hi = stats.t.interval(0.95, len(vals) - 1, loc=sum(vals) / 3, scale=stats.sem(vals))
    assert math.isclose(a["mean"], sum(vals) / 3) and math.isclose(a["ci95"], (hi - lo) / 2, rel_tol=1e-9)
    assert aggregate(rows[:1])[("cn", "maddpg", "clean", "agent")]["ci95"] is None


def test_cli_constants_match_the_package():
    from torchrl_mgspa.bench.grid import ALGO_VARIANTS
    from torchrl_mgspa.cli import bench as cli_bench

    assert tuple(cli_bench.PROFILES) == tuple(PROFILES) and tuple(cli_bench.ALGOS) == tuple(ALGO_VARIANTS)


def test_killed_training_job_restarts_from_scratch_and_ends_as_uninterrupted(tmp_path):
    """A bench training job killed mid-run leaves a half-written run directory; the rerun removes it and
    trains from the start, so its weights are those of a run that was never stopped."""
    import torch

    from torchrl_mgspa.bench.grid import Job
    from torchrl_mgspa.bench.runner import _train

    cfg = {"algo": "maddpg", "scenario": "cn", "episodes": 8, "warmup_frames": 50, "batch_size": 32, "iterations": 2,
           "hidden": 16, "buffer_size": 2000, "checkpoint_every": 4, "frames_per_update": 50, "save_buffer": False}
    job = Job(id="t", kind="train", scenario="cn", variant="maddpg", seed=0, run_dir="runs/cn/maddpg-s0",
              weights="weights/cn/maddpg-s0", train=cfg)
    ref = tmp_path / "ref"
    _train(job, ref)
    out = tmp_path / "b"
    half = out / job.run_dir
    half.mkdir(parents=True)
    (half / "config.json").write_text("{}")  # what a kill leaves: a run directory without a finished run
    (half / "log.mcap").write_bytes(b"\x89MCAP0\r\n")
    res = _train(job, out)
    assert res["summary"]["episodes"] == 8 and res["weights"] == job.weights
    a = torch.load(ref / job.weights / "weights.pt", weights_only=True)["loss"]
    b = torch.load(out / job.weights / "weights.pt", weights_only=True)["loss"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
