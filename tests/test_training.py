"""`mgspa train` / `mgspa eval` end to end, determinism, checkpoints, resume, failures and bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import params, toy
from torchrl_mgspa.cli import main
from torchrl_mgspa.loggers import read_mcap
from torchrl_mgspa.training import TrainConfig
from torchrl_mgspa.training.checkpoint import CHECKPOINT_FORMAT, load_checkpoint, write_checkpoint
from torchrl_mgspa.training.trainer import Trainer, TrainingStopped

ALGOS = ["maddpg", "m3ddpg", "rmaac"]


TOY_FLAGS = ["--scenario", "cn", "--episodes", "8", "--warmup-frames", "50", "--batch-size", "32",
             "--iterations", "2", "--hidden", "16", "--buffer-size", "2000", "--checkpoint-every", "4",
             "--frames-per-update", "50", "--no-progress", "--test-episodes", "0"]


def episode_rewards(run_dir: Path) -> list[dict]:
    return [e["reward"] for e in read_mcap(run_dir).episodes]


@pytest.mark.parametrize("algo", ALGOS)
def test_train_then_eval_end_to_end(tmp_path, capsys, algo):
    out = tmp_path / "run"
    assert main(["train", "--algo", algo, *TOY_FLAGS, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 8 and summary["frames"] == 8 * 25
    assert summary["update_rounds"] == (8 * 25 - 50) // 50 + 1
    for f in ("config.json", "checkpoint.pt", "summary.json", "log.mcap"):
        assert (out / f).is_file(), f
    log = read_mcap(out)
    assert log.clean_close and log.channels["/train/episode"] == 8
    assert log.channels["/train/update"] == summary["update_rounds"]
    attack = "trained" if algo == "rmaac" else "random"
    assert main(["eval", str(out), "--attack", attack, "--episodes", "3", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["attack"] == attack and res["episodes"] == 3 and res["seed"] == 0
    assert set(res["teams"]) == {"agent"}
    assert math.isfinite(res["teams"]["agent"]["mean_reward"]) and res["teams"]["agent"]["var_reward"] >= 0
    assert read_mcap(res["log"]).channels["/eval/episode"] == 3


def test_rmaac_perturbs_within_epsilon_and_logs_it(tmp_path):
    out = tmp_path / "run"
    Trainer(toy("rmaac", epsilon=0.3), out).run()
    eps = read_mcap(out).episodes
    pert = [p["max"] for e in eps for p in e["perturbation"].values()]
    # L∞ box: the logged L∞ size of s̃ − s is within ε, and the adversaries do perturb.
    assert max(pert) <= 0.3 + 1e-5 and max(pert) > 0.01


@pytest.mark.parametrize("algo", ALGOS)
def test_same_seed_same_run_different_seed_differs(tmp_path, algo):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    Trainer(toy(algo), a).run()
    Trainer(toy(algo), b).run()
    Trainer(toy(algo, seed=1), c).run()
    assert episode_rewards(a) == episode_rewards(b)
    pa, pb, pc = params(a), params(b), params(c)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert episode_rewards(a) != episode_rewards(c)
    assert any(not torch.equal(pa[k], pc[k]) for k in pa)


def _run_cli(args: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "torchrl_mgspa.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.parametrize("algo", ["maddpg", "rmaac"])
def test_sigkill_then_resume_equals_uninterrupted(tmp_path, algo):
    flags = [*TOY_FLAGS, "--algo", algo, "--episodes", "16", "--checkpoint-every", "4"]
    ref, run = tmp_path / "ref", tmp_path / "run"
    p = _run_cli(["train", *flags, "--out", str(ref)])
    q = _run_cli(["train", *flags, "--out", str(run)])
    # Kill q at a point after its first checkpoint, mid-run.
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and q.poll() is None:
        if (run / "checkpoint.pt").exists() and len(read_mcap(run).episodes) >= 6:
            break
        time.sleep(0.05)
    assert q.poll() is None, "the run ended before it could be killed"
    logged = len(read_mcap(run).episodes)
    q.send_signal(signal.SIGKILL)
    q.wait()
    # the killed run's log is truncated, yet every episode it had logged is recovered
    killed = read_mcap(run)
    assert not killed.clean_close and len(killed.episodes) >= logged >= 6
    assert p.wait() == 0, p.stderr.read()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert episode_rewards(run) == episode_rewards(ref)
    episodes = [e["episode"] for e in read_mcap(run).episodes]
    assert episodes == list(range(16))  # every episode exactly once
    pr, pk = params(ref), params(run)
    assert all(torch.equal(pr[k], pk[k]) for k in pr)


def test_kill_during_checkpoint_write_keeps_previous(tmp_path):
    target = tmp_path / "checkpoint.pt"
    write_checkpoint({"format": CHECKPOINT_FORMAT, "config": {"algo": "maddpg"}, "value": 1}, target)
    script = f"""
import os, signal, torch
import torchrl_mgspa.training.checkpoint as ck
real_fdopen = os.fdopen
def dying_fdopen(fd, mode):
    f = real_fdopen(fd, mode)
    class Half:
        def write(self, data):
            f.write(bytes(data)[: len(data) // 2]); f.flush(); os.kill(os.getpid(), signal.SIGKILL)
        def __getattr__(self, n): return getattr(f, n)
        def __enter__(self): return self
        def __exit__(self, *a): f.close()
    return Half()
ck.os.fdopen = dying_fdopen
ck.write_checkpoint({{"format": ck.CHECKPOINT_FORMAT, "config": {{"algo": "maddpg"}}, "value": 2, "big": torch.zeros(100000)}}, {str(target)!r})
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert r.returncode == -signal.SIGKILL
    assert load_checkpoint(target)["value"] == 1


def test_non_finite_loss_stops_with_last_good_checkpoint(tmp_path, monkeypatch):
    tr = Trainer(toy("maddpg", episodes=12, checkpoint_every=0), tmp_path / "run")
    real = tr.parts.loss.loss_value
    calls = {"n": 0}

    def poisoned(batch):
        calls["n"] += 1
        v, meta = real(batch)
        if calls["n"] == 3:
            snapshot.update({k: t.clone() for k, t in tr.parts.loss.state_dict().items()})
            return v * float("nan"), meta
        return v, meta

    snapshot: dict = {}
    monkeypatch.setattr(tr.parts.loss, "loss_value", poisoned)
    with pytest.raises(TrainingStopped, match=r"loss_value is nan at update round 2.*last good state"):
        tr.run()
    saved = params(tmp_path / "run")
    assert all(torch.isfinite(t).all() for t in saved.values() if t.is_floating_point())
    assert all(torch.equal(saved[k], snapshot[k]) for k in snapshot)


def test_disk_full_mid_run_stops_cleanly_with_last_checkpoint(tmp_path, monkeypatch):
    import errno

    import torchrl_mgspa.training.trainer as trainer_mod

    tr = Trainer(toy("maddpg", episodes=12, checkpoint_every=4), tmp_path / "run")
    real = trainer_mod.write_checkpoint
    calls = {"n": 0}

    def full(obj, path):
        calls["n"] += 1
        if calls["n"] >= 3:  # 1: the run's start, 2: episode 4, 3: episode 8
            raise OSError(errno.ENOSPC, "No space left on device")
        real(obj, path)

    monkeypatch.setattr(trainer_mod, "write_checkpoint", full)
    with pytest.raises(TrainingStopped, match=r"No space left on device.*last checkpoint .* \(episode 4\) is intact"):
        tr.run()
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["counters"]["episodes"] == 4


def _bad_inputs(tmp_path: Path):
    good_run = tmp_path / "good"
    Trainer(toy("maddpg", episodes=4), good_run).run()
    not_a_run = tmp_path / "empty"
    not_a_run.mkdir()
    other_algo = tmp_path / "other"
    other_algo.mkdir()
    cfg = json.loads((good_run / "config.json").read_text())
    cfg["algo"] = "rmaac"
    (other_algo / "config.json").write_text(json.dumps(cfg))
    (other_algo / "checkpoint.pt").write_bytes((good_run / "checkpoint.pt").read_bytes())
    truncated = tmp_path / "truncated"
    truncated.mkdir()
    (truncated / "config.json").write_text((good_run / "config.json").read_text())
    data = (good_run / "checkpoint.pt").read_bytes()
    (truncated / "checkpoint.pt").write_bytes(data[: len(data) // 3])
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "config.json").write_text((good_run / "config.json").read_text())
    torch.save({"hello": 1}, foreign / "checkpoint.pt")
    readonly = tmp_path / "ro"
    readonly.mkdir()
    (readonly / "file").write_text("x")
    return [
        (["train", "--scenario", "nope"], "unknown scenario 'nope'"),
        (["train", "--algo", "ppo"], "invalid choice: 'ppo'"),
        (["train", "--backend", "gym"], "invalid choice: 'gym'"),
        (["train", "--epsilon", "-1"], "epsilon must be a finite number > 0; got -1.0"),
        (["train", "--epsilon", "nan"], "epsilon must be a finite number > 0; got nan"),
        (["train", "--sigma", "-0.5"], "sigma must be a finite number >= 0; got -0.5"),
        (["train", "--lr", "inf"], "lr must be a finite number > 0; got inf"),
        (["train", "--adv-lr", "0"], "adv_lr must be a finite number > 0; got 0.0"),
        (["train", "--episodes", "0"], "episodes must be an integer >= 1; got 0"),
        (["train", "--gamma", "1.5"], "gamma must be a finite number >= 0 and < 1; got 1.5"),
        (["train", "--threads", "0"], "--threads must be an integer >= 1; got 0"),
        (["eval", str(good_run), "--threads", "0"], "--threads must be an integer >= 1; got 0"),
        (["train", "--out", str(readonly / "file" / "sub")], "--out: cannot write"),
        (["train", "--resume", str(not_a_run)], "is not a training run"),
        (["train", "--resume", str(other_algo)], "was trained with algo='maddpg', but algo='rmaac'"),
        (["train", "--resume", str(truncated)], "is not a torchrl_mgspa checkpoint of this format (it carries no checksum"),
        (["train", "--resume", str(foreign)], "is not a torchrl_mgspa checkpoint"),
        (["eval", str(good_run), "--attack", "bogus"], "invalid choice: 'bogus'"),
        (["eval", str(good_run), "--attack", "trained"], "needs trained state adversaries"),
        (["eval", str(good_run), "--episodes", "0"], "episodes must be an integer >= 1; got 0"),
        (["eval", str(not_a_run)], "is not a training run"),
    ]


def test_every_bad_input_gives_one_line_and_exit_2(tmp_path, capsys):
    for argv, message in _bad_inputs(tmp_path):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse's own errors (choices) exit 2 with a usage line
            rc = e.code
        err = capsys.readouterr().err
        assert rc == 2, (argv, err)
        assert message in err, (argv, err)
        assert "Traceback" not in err, (argv, err)
        last = err.strip().splitlines()[-1]
        assert last.startswith("mgspa") and message in last, (argv, last)


def test_python_api_raises_the_same_message():
    with pytest.raises(ValueError, match="epsilon must be a finite number > 0; got -1"):
        TrainConfig(epsilon=-1)
    with pytest.raises(ValueError, match="algo must be one of rmaac, maddpg, m3ddpg; got 'ppo'"):
        TrainConfig(algo="ppo")
    with pytest.raises(ValueError, match="unknown scenario"):
        TrainConfig(scenario="nope")


def test_existing_run_is_not_overwritten(tmp_path):
    Trainer(toy("maddpg", episodes=4), tmp_path / "run").run()
    with pytest.raises(ValueError, match="already holds a run; use --resume"):
        Trainer(toy("maddpg", episodes=4), tmp_path / "run")


@pytest.mark.parametrize("algo", ["maddpg", "rmaac"])
def test_history_dependent_policies_train_and_evaluate(tmp_path, algo):
    out = tmp_path / "run"
    tr = Trainer(toy(algo, history=4, episodes=4), out)
    actor = tr.parts.actors["agent"]
    assert ("agent", "observation_history") in actor.in_keys
    tr.run()
    from torchrl_mgspa.evaluation import evaluate

    res = evaluate(out, attack="trained" if algo == "rmaac" else "none", episodes=2)
    assert math.isfinite(res["teams"]["agent"]["mean_reward"])


def test_m3ddpg_teams_follow_mpe_sides():
    from torchrl_mgspa.training.build import m3ddpg_teams

    nc = m3ddpg_teams(["speaker", "listener"])
    assert nc["speaker"] == nc["listener"]  # cooperative: both are teammates
    pd = m3ddpg_teams(["adversary", "agent"])
    assert pd["adversary"] != pd["agent"]
    wc = m3ddpg_teams(["leadadversary", "adversary", "agent"])
    assert wc["leadadversary"] == wc["adversary"] != wc["agent"]


def test_vmas_backend_trains_vectorised_and_evaluates(tmp_path):
    out = tmp_path / "run"
    summary = Trainer(toy("rmaac", backend="vmas", num_envs=4, scenario="pd"), out).run()
    assert summary["episodes"] == 8 and summary["frames"] == 8 * 25
    assert read_mcap(out).channels["/train/episode"] == 8
    from torchrl_mgspa.evaluation import evaluate

    res = evaluate(out, attack="trained", episodes=2)
    assert set(res["teams"]) == {"adversary", "agent"}


@pytest.mark.parametrize("algo", ["maddpg", "rmaac"])
def test_shared_parameters_train(tmp_path, algo):
    tr = Trainer(toy(algo, share_params=True, episodes=4), tmp_path / "run")
    n_shared = sum(p.numel() for p in tr.parts.loss.actor_parameters())
    per_agent = Trainer(toy(algo, episodes=4), tmp_path / "other")
    assert 3 * n_shared == sum(p.numel() for p in per_agent.parts.loss.actor_parameters())
    summary = tr.run()
    assert summary["update_rounds"] > 0 and math.isfinite(summary["recent_mean_reward"])
