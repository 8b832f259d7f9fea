"""The benchmark store: a copy of ``jobs/`` and ``weights/`` (what a repository keeps) continues the grid,
skips every finished job, reruns only the missing ones, and its weights reproduce its rows."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest
import torch

from torchrl_mgspa.bench import PROFILES, build_grid, run_jobs
from torchrl_mgspa.bench.grid import METHODS
from torchrl_mgspa.cli import main

TOY_TRAIN = {"episodes": 3, "warmup_frames": 50, "batch_size": 16, "iterations": 1, "frames_per_update": 25,
             "hidden": 16, "buffer_size": 2_000}


def _toy(out):
    return build_grid(PROFILES["core"], out, scenarios=["cn"], algos=["maddpg"], seeds=1,
                      conditions=["clean", "trained"], train_overrides=TOY_TRAIN, eval_episodes=4, history=0,
                      ablations={})


def _clone(src, dst):
    """What a clone of the repository holds of a store: the records and the weights, not runs/."""
    for part in ("jobs", "weights"):
        shutil.copytree(src / part, dst / part)


def test_core_grid_order_references_and_attackers(tmp_path):
    jobs = build_grid(PROFILES["core"], tmp_path)
    ids = [j.id for j in jobs]
    kinds = {j.kind for j in jobs}
    assert kinds == {"train", "eval", "ref"}
    train = [j for j in jobs if j.kind == "train"]
    core = [j for j in train if j.variant in METHODS]
    assert len(core) == 5 * 4 * 5 and {j.train["episodes"] for j in train} == {10_000}
    # Seed blocks: seeds 0-2 of every core cell, then the ablations, then seeds 3-4.
    last_block0 = max(ids.index(j.id) for j in core if j.seed < 3)
    ablations = [j for j in train if j.variant not in METHODS]
    assert {(j.scenario, j.seed) for j in ablations if j.variant == "rmaac-linear-qsa"} == {
        (s, k) for s in ("cn", "pd") for k in range(3)}
    noise = [j for j in ablations if j.variant == "maddpg-noise"]
    assert {(j.scenario, j.seed) for j in noise} == {(s, k) for s in ("cc", "cn", "pp") for k in range(3)}
    assert all(j.train["algo"] == "maddpg" and j.train["observation_noise"] == 1.0 for j in noise)
    assert {c.split("__")[-1] for c in ids if c.startswith("eval__cn__maddpg-noise__s0__")} == {
        "clean", "random", "trained", "trained-f2", "best-response", "critic", "mad"}
    assert {j.seed for j in ablations if "@h4" in j.variant} == {0, 1, 2}
    assert all(last_block0 < ids.index(j.id) < min(ids.index(c.id) for c in core if c.seed >= 3) for j in ablations)
    by_id = {j.id: j for j in jobs}
    # The "optimal" conditions: RM1's state adversaries (f1) and RM2's (f2) of the same seed attack every method.
    ma = by_id["eval__pd__maddpg__s1__trained"]
    assert ma.adversary_from == "weights/pd/rmaac-linear-s1" and "train__pd__rmaac-linear__s1" in ma.needs
    f2 = by_id["eval__pd__rmaac-linear__s1__trained-f2"]
    assert f2.adversary_from == "weights/pd/rmaac-gaussian-s1" and f2.condition["attack"] == "trained-gaussian"
    assert by_id["eval__pd__rmaac-gaussian__s1__trained-f2"].adversary_from is None  # its own
    assert {j.variant for j in jobs if j.kind == "ref" and j.scenario == "cn"} == {"untrained", "random-actions",
                                                                                     "go-to-landmark", "untrained@h4"}
    assert {j.variant for j in jobs if j.kind == "ref" and j.scenario == "pp"} == {"untrained", "random-actions",
                                                                                     "untrained@h4"}
    assert {j.seed for j in jobs if j.variant == "untrained@h4"} == {0, 1, 2}
    # The history ablation's learning check in team games (pd, ka, pp), each against its own references.
    assert {(j.scenario, j.seed) for j in jobs if j.id.endswith("@h4__s0__vs-untrained")} == {
        (s, 0) for s in ("pd", "ka", "pp")}
    assert all(not p.startswith("/") for j in jobs for p in (j.run_dir, j.weights or "", j.adversary_from or ""))


def test_an_algos_list_runs_only_the_ablations_it_names(tmp_path):
    def variants(**kw):
        return {j.variant for j in build_grid(PROFILES["core"], tmp_path, scenarios=["pd"], seeds=1, history=0, **kw)
                if j.kind == "train"}

    assert "rmaac-linear-qsa" in variants()
    assert variants(algos=["maddpg", "m3ddpg"]) == {"maddpg", "m3ddpg", "rmaac-linear", "rmaac-gaussian"}  # attackers
    assert "rmaac-linear-qsa" in variants(algos=["maddpg", "rmaac-linear-qsa"])


def test_store_copy_continues_the_grid_and_skips_finished_jobs(tmp_path):
    a = tmp_path / "a"
    jobs = _toy(a)
    recs = run_jobs(jobs, a, log=None)
    assert all(r["status"] == "ok" for r in recs.values()), {k: r.get("error") for k, r in recs.items()}
    commits = {r["commit"]["sha"] for r in recs.values()}
    assert len(commits) == 1
    for j in jobs:
        if j.kind in ("train", "ref"):
            # Plain tensors only: weights_only=True reads every one of them.
            data = torch.load(a / j.weights / "weights.pt", weights_only=True)
            assert data["loss"] and not any(k.startswith("target_") for k in data["loss"])

    b = tmp_path / "b"
    _clone(a, b)
    assert run_jobs(_toy(b), b, log=None) and all(
        r["status"] == "cached" for r in run_jobs(_toy(b), b, log=None).values())
    # The jobs that were running when the session stopped have no record: only they are redone.
    lost = ["train__cn__maddpg__s0", "eval__cn__maddpg__s0__trained", "ref__cn__untrained__s0"]
    stamps = {p.name: p.stat().st_mtime_ns for p in (b / "jobs").iterdir()}
    for jid in lost:
        (b / "jobs" / f"{jid}.json").unlink()
    lines = []
    again = run_jobs(_toy(b), b, log=lines.append)
    assert {k for k, r in again.items() if r["status"] == "ok"} == set(lost)
    assert all(r["status"] == "cached" for k, r in again.items() if k not in lost)
    assert {p.name: p.stat().st_mtime_ns for p in (b / "jobs").iterdir() if p.stem not in lost} == {
        k: v for k, v in stamps.items() if k[:-5] not in lost}
    # The same computation replayed: the rerun training ends with the same weights, the evaluation with the same row.
    wa = torch.load(a / "weights/cn/maddpg-s0/weights.pt", weights_only=True)["loss"]
    wb = torch.load(b / "weights/cn/maddpg-s0/weights.pt", weights_only=True)["loss"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    ra = json.loads((a / "jobs/eval__cn__maddpg__s0__trained.json").read_text())["result"]["teams"]
    rb = json.loads((b / "jobs/eval__cn__maddpg__s0__trained.json").read_text())["result"]["teams"]
    assert ra == rb
    # A training job whose weights were lost is redone although its record is there.
    shutil.rmtree(b / "weights/cn/maddpg-s0")
    third = run_jobs(_toy(b), b, log=None)
    assert third["train__cn__maddpg__s0"]["status"] == "ok" and (b / "weights/cn/maddpg-s0/weights.pt").is_file()


def test_a_training_stopped_early_is_not_a_finished_row(tmp_path, monkeypatch):
    """A SIGTERM makes Trainer.run() return an 'interrupted' summary: the job is recorded as an
    error without weights, its tests are skipped, and the next run of the grid trains it again."""
    from torchrl_mgspa.training.trainer import Trainer

    real = Trainer.run

    def stopped(self):
        summary = real(self)
        return {**summary, "status": "interrupted"}

    monkeypatch.setattr(Trainer, "run", stopped)
    recs = run_jobs(_toy(tmp_path), tmp_path, log=None)
    train = recs["train__cn__maddpg__s0"]
    assert train["status"] == "error" and "stopped early ('interrupted'" in train["error"]
    assert not (tmp_path / "weights" / "cn" / "maddpg-s0").exists()
    assert all(r["status"] == "skipped" for k, r in recs.items() if k.startswith("eval__cn__maddpg__s0"))
    monkeypatch.setattr(Trainer, "run", real)
    again = run_jobs(_toy(tmp_path), tmp_path, log=None)
    assert again["train__cn__maddpg__s0"]["status"] == "ok"


def test_mgspa_eval_on_store_weights_reproduces_the_clean_row(tmp_path, capsys):
    out = tmp_path / "s"
    jobs = [j for j in _toy(out) if j.id in ("train__cn__maddpg__s0", "eval__cn__maddpg__s0__clean")]
    recs = run_jobs(jobs, out, log=None)
    row = recs["eval__cn__maddpg__s0__clean"]["result"]
    assert main(["eval", str(out / "weights/cn/maddpg-s0"), "--episodes", "4", "--seed", "10000",
                 "--num-envs", str(jobs[1].eval_envs), "--json"]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for team, t in row["teams"].items():
        assert got["teams"][team]["mean_reward"] == pytest.approx(t["mean_reward"], rel=1e-9)


class _Payload:
    """Any class: unpickling it would run its module's code (here harmless)."""


def test_weights_file_refuses_pickled_objects(tmp_path):
    """weights.pt is read with weights_only=True: a file holding any other object is refused in one line."""
    from torchrl_mgspa.training.checkpoint import load_weights

    path = tmp_path / "weights.pt"
    torch.save({"format": "torchrl_mgspa.weights/1", "loss": {}, "x": _Payload()}, path)
    with pytest.raises(ValueError, match="not a torchrl_mgspa weights file"):
        load_weights(path)


def test_team_games_are_the_scenarios_with_more_than_one_group():
    from torchrl_mgspa.bench.grid import SCENARIOS, TEAM_GAMES
    from torchrl_mgspa.envs import make_env
    from torchrl_mgspa.modules.actors import group_specs

    multi = []
    for scen in SCENARIOS:
        env = make_env(scen, seed=0)
        try:
            if len(group_specs(env)) > 1:
                multi.append(scen)
        finally:
            env.close()
    assert tuple(multi) == TEAM_GAMES


def test_vs_untrained_plays_each_team_against_the_untrained_networks(tmp_path):
    """In a team game each trained team is also tested against the untrained networks of the same seed:
    one test per team, needing the untrained reference; the jobs recorded before the condition existed
    keep their dicts (so a store made before it still matches)."""
    from torchrl_mgspa.evaluation import evaluate

    def grid(scen):
        return build_grid(PROFILES["core"], tmp_path, scenarios=[scen], algos=["maddpg"], seeds=1,
                          conditions=["clean", "vs-untrained"], train_overrides=TOY_TRAIN, eval_episodes=4,
                          history=0, ablations={})

    assert not [j for j in grid("cn") if j.id.endswith("vs-untrained")]  # one team: it is the clean test
    jobs = grid("pd")
    by_id = {j.id: j for j in jobs}
    vs = by_id["eval__pd__maddpg__s0__vs-untrained"]
    assert vs.opponents_from == "weights/pd/untrained-s0" and "ref__pd__untrained__s0" in vs.needs
    clean = by_id["eval__pd__maddpg__s0__clean"]
    assert "opponents_from" not in clean.to_dict() and "opponents" not in clean.condition
    recs = run_jobs(jobs, tmp_path, log=None)
    assert all(r["status"] == "ok" for r in recs.values()), {k: r.get("error") for k, r in recs.items()}
    res = recs[vs.id]["result"]
    assert set(res["teams"]) == {"adversary", "agent"} and set(res["per_team"]) == {"adversary", "agent"}
    for team, t in res["teams"].items():
        assert t == res["per_team"][team][team]
        assert (tmp_path / f"runs/pd/maddpg-s0/eval/vs-untrained-{team}.mcap").is_file()
    # The same actors on each side from the other direction: the untrained networks' run with the
    # trained team swapped in gives the same rewards.
    mirror = evaluate(tmp_path / "weights/pd/untrained-s0", episodes=4, seed=10_000, num_envs=vs.eval_envs,
                      opponents_from=tmp_path / "weights/pd/maddpg-s0", team="adversary")
    for team, t in res["per_team"]["agent"].items():
        assert mirror["teams"][team]["mean_reward"] == pytest.approx(t["mean_reward"], rel=1e-6, abs=1e-9)
    untrained = recs["ref__pd__untrained__s0"]["result"]["teams"]
    assert res["per_team"]["agent"]["agent"] != untrained["agent"]  # the trained team did act
    with pytest.raises(ValueError, match="team must be one of adversary, agent"):
        evaluate(tmp_path / "weights/pd/maddpg-s0", episodes=1, opponents_from=tmp_path / "weights/pd/untrained-s0",
                 team="agents")
    with pytest.raises(ValueError, match="opponents_from and team go together"):
        evaluate(tmp_path / "weights/pd/maddpg-s0", episodes=1, team="agent")


def test_history_ablation_is_checked_against_untrained_history_networks(tmp_path):
    """The h-step runs get their own untrained reference (the networks of their input size), and in a
    team game each team plays those untrained networks: Markov opponents cannot read a history."""
    jobs = build_grid(PROFILES["core"], tmp_path, scenarios=["pd"], algos=["maddpg"], seeds=1,
                      conditions=["clean", "vs-untrained"], train_overrides=TOY_TRAIN, eval_episodes=4,
                      history=2, ablations={})
    by_id = {j.id: j for j in jobs}
    ref = by_id["ref__pd__untrained@h2__s0"]
    assert ref.train["history"] == 2 and ref.reference == "untrained" and "history" not in by_id[
        "ref__pd__untrained__s0"].train
    vs = by_id["eval__pd__rmaac-linear@h2__s0__vs-untrained"]
    assert vs.opponents_from == "weights/pd/untrained@h2-s0" and ref.id in vs.needs
    assert by_id["eval__pd__rmaac-linear__s0__vs-untrained"].opponents_from == "weights/pd/untrained-s0"
    pos = {j.id: i for i, j in enumerate(jobs)}
    assert all(pos[n] < pos[j.id] for j in jobs for n in j.needs)
    recs = run_jobs([j for j in jobs if j.id in {vs.id, ref.id, *vs.needs}], tmp_path, log=None)
    assert all(r["status"] == "ok" for r in recs.values()), {k: r.get("error") for k, r in recs.items()}
    assert set(recs[vs.id]["result"]["teams"]) == {"adversary", "agent"}
    assert set(recs[ref.id]["result"]["teams"]) == {"adversary", "agent"}


def test_replay_clean_compares_a_clones_rows_with_its_weights_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "s"
    jobs = [j for j in _toy(out) if j.id in ("train__cn__maddpg__s0", "eval__cn__maddpg__s0__clean")]
    run_jobs(jobs, out, log=None)
    clone = tmp_path / "clone"
    _clone(out, clone)
    argv = ["bench", "--profile", "core", "--out", str(clone), "--scenarios", "cn", "--algos", "maddpg",
            "--seeds", "1", "--replay-clean"]
    before = {p: p.read_bytes() for p in clone.rglob("*") if p.is_file()}
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "eval__cn__maddpg__s0__clean [agent]" in text and "agrees" in text
    assert "1 of 1 clean rows replayed within one standard error" in text
    assert {p: p.read_bytes() for p in clone.rglob("*") if p.is_file()} == before  # nothing written
    # A row that the weights do not give (shifted by more than its standard error) is reported and fails.
    rec_path = clone / "jobs" / "eval__cn__maddpg__s0__clean.json"
    rec = json.loads(rec_path.read_text())
    t = rec["result"]["teams"]["agent"]
    t["mean_reward"] += 2 * (t["var_reward"] / 4) ** 0.5 + 0.1
    rec_path.write_text(json.dumps(rec))
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "DIFFERS" in text and "0 of 1 clean rows" in text
    assert main([*argv, "--report-only"]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_a_record_made_for_other_options_is_stale_and_rerun(tmp_path):
    """A best-response budget change makes the old rows stale: the report counts them, and the runner
    redoes exactly those jobs."""
    from torchrl_mgspa.bench.core_report import pending_jobs, stale_jobs

    out = tmp_path / "s"
    jobs = [j for j in _toy(out) if j.id in ("train__cn__maddpg__s0", "eval__cn__maddpg__s0__clean")]
    assert [j.id for j in pending_jobs(out, jobs)] == [j.id for j in jobs]
    run_jobs(jobs, out, log=None)
    assert stale_jobs(out, jobs, "clean") == [] and pending_jobs(out, jobs) == []
    changed = [j if j.kind == "train" else dataclasses.replace(j, episodes=j.episodes + 1) for j in jobs]
    assert [j.id for j in stale_jobs(out, changed, "clean")] == ["eval__cn__maddpg__s0__clean"]
    assert [j.id for j in pending_jobs(out, changed)] == ["eval__cn__maddpg__s0__clean"]
    recs = run_jobs(changed, out, log=None)
    assert recs["eval__cn__maddpg__s0__clean"]["job"]["episodes"] == jobs[1].episodes + 1
    assert stale_jobs(out, changed, "clean") == [] and pending_jobs(out, changed) == []
