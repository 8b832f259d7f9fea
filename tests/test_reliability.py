"""Reliability and security of runs (issue 18; Ctrl-C and extend-by-resume of issue 21).

No code runs from a crafted file; a checkpoint and its replay buffer are one checksummed unit and a
kill between their writes resumes bit for bit; one process per run directory; ``--out`` never reuses
a run; Ctrl-C checkpoints and says so in one line; ``--resume --episodes N`` extends a run; a copied
run resumes touching only itself; a full disk stops in one line naming the checkpoint that exists.
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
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
from torchrl_mgspa.training.checkpoint import CHECKPOINT_FORMAT, atomic_torch_save, load_checkpoint
from torchrl_mgspa.training.trainer import Trainer, TrainingStopped


TOY_FLAGS = ["--scenario", "cn", "--warmup-frames", "50", "--batch-size", "32", "--iterations", "2",
             "--hidden", "16", "--buffer-size", "2000", "--frames-per-update", "50", "--no-progress"]


def same_params(a: Path, b: Path) -> bool:
    pa, pb = params(a), params(b)
    return pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)


def logged_episodes(run_dir: Path) -> list[int]:
    return [e["episode"] for e in read_mcap(run_dir).episodes]


def one_line_error(capsys, rc, message: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mgspa: error:") and message in lines[0], err
    return lines[0]


class _Crash(Exception):
    pass


def _crash_after(monkeypatch, batches: int) -> None:
    """The next Trainer dies (like a SIGKILL: no handler runs) in its batch number ``batches + 1``."""
    real, seen = Trainer._on_batch, {"n": 0}

    def on_batch(self, batch):
        seen["n"] += 1
        if seen["n"] > batches:
            raise _Crash
        real(self, batch)

    monkeypatch.setattr(Trainer, "_on_batch", on_batch)


def _tree_digest(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file() and p.name != ".lock"}


# ----------------------------------------------------------------------------- crafted pickles
class _Evil:
    """Unpickling this creates the marker file (with weights_only=False, as the package used to load)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


@pytest.fixture(scope="module")
def rmaac_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("good") / "rmaac"
    Trainer(toy("rmaac", episodes=4, checkpoint_every=0), out).run()
    assert sorted((out / "adversary_snapshots").glob("ep*.pt"))
    return out


def _evil_copy(run: Path, dest: Path, marker: Path, *, snapshots: bool = False) -> Path:
    shutil.copytree(run, dest)
    payload = {"format": CHECKPOINT_FORMAT, "config": json.loads((run / "config.json").read_text()),
               "x": _Evil(marker)}
    # Sealed like the package's own files: the seal is a checksum, not a signature, so an attacker can
    # seal a crafted file too, and weights_only is what must refuse it.
    if snapshots:
        for snap in (dest / "adversary_snapshots").glob("ep*.pt"):
            atomic_torch_save({"agent": _Evil(marker)}, snap)
    else:
        atomic_torch_save(payload, dest / "checkpoint.pt")
    return dest


def test_the_crafted_pickle_would_run_code(tmp_path):
    marker = tmp_path / "marker"
    torch.save({"x": _Evil(marker)}, tmp_path / "evil.pt")
    torch.load(tmp_path / "evil.pt", weights_only=False)
    assert marker.exists()  # so the routes below would create it, had they unpickled it


@pytest.mark.parametrize("route", ["eval", "resume", "adversary-from", "non-optimal"])
def test_no_route_runs_code_from_a_crafted_file(tmp_path, capsys, rmaac_run, route):
    marker = tmp_path / "marker"
    evil = _evil_copy(rmaac_run, tmp_path / "evil", marker, snapshots=route == "non-optimal")
    argv = {
        "eval": ["eval", str(evil), "--episodes", "1"],
        "resume": ["train", "--resume", str(evil), "--episodes", "8", "--no-progress"],
        "adversary-from": ["eval", str(rmaac_run), "--attack", "trained", "--adversary-from", str(evil),
                           "--episodes", "1", "--log", str(tmp_path / "e.mcap")],
        "non-optimal": ["eval", str(evil), "--attack", "non-optimal", "--episodes", "1"],
    }[route]
    rc = main(argv)
    line = one_line_error(capsys, rc, "refused (loading them could run code)")
    assert "holds objects other than tensors and plain data" in line
    assert not marker.exists()


def test_checkpoints_and_snapshots_load_with_weights_only(rmaac_run):
    import zipfile

    ckpt = torch.load(rmaac_run / "checkpoint.pt", weights_only=True)
    assert isinstance(ckpt["rng"]["numpy"], list)
    for path in [rmaac_run / "checkpoint.pt", *(rmaac_run / "adversary_snapshots").glob("ep*.pt")]:
        torch.load(path, weights_only=True)  # the seal leaves the file a plain torch file
        comment = zipfile.ZipFile(path).comment
        assert comment.startswith(b"torchrl_mgspa-sha256:") and len(comment) == 21 + 64


# ----------------------------------------------------------------------------- corrupted files
def test_byte_flipped_checkpoint_is_refused(tmp_path, rmaac_run):
    """A flipped byte anywhere in checkpoint.pt is refused: in a tensor record, in the zip headers and
    alignment padding torch's reader ignores, in the pickle, in the seal itself."""
    import io
    import zipfile

    data = (rmaac_run / "checkpoint.pt").read_bytes()
    infos = zipfile.ZipFile(io.BytesIO(data)).infolist()
    g = torch.Generator().manual_seed(0)
    positions = torch.randint(len(data), (48,), generator=g).tolist()  # anywhere
    for info in infos[:4]:  # a local header, its padding (the extra field) and its record's first byte
        start = info.header_offset + 30 + len(info.filename.encode())
        positions += [info.header_offset + 14, start, start + len(info.extra) - 1, start + len(info.extra)]
    positions += [len(data) - 1, len(data) - 64 - 21 - 1, len(data) - 64 - 21 - 22]  # seal, its length, end record
    for pos in positions:
        flipped = bytearray(data)
        flipped[pos] ^= 0x5A
        path = tmp_path / "checkpoint.pt"
        path.write_bytes(bytes(flipped))
        with pytest.raises(ValueError) as info:
            load_checkpoint(path)
        msg = str(info.value)
        assert "\n" not in msg and ("corrupted" in msg or "carries no checksum" in msg), (pos, msg)


def test_byte_flipped_snapshot_is_refused(tmp_path, rmaac_run):
    from torchrl_mgspa.training.checkpoint import safe_torch_load

    snap = sorted((rmaac_run / "adversary_snapshots").glob("ep*.pt"))[0]
    data = bytearray(snap.read_bytes())
    data[len(data) // 2] ^= 0x01
    (tmp_path / "ep0.pt").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupted"):
        safe_torch_load(tmp_path / "ep0.pt", "adversary snapshot")


def test_unsealed_weights_file_still_loads(tmp_path):
    """Weights written before the seal existed (the results store's older rows) load as before."""
    from torchrl_mgspa.training.checkpoint import WEIGHTS_FORMAT, load_weights

    torch.save({"format": WEIGHTS_FORMAT, "episodes_trained": 1, "loss": {"w": torch.ones(2)}}, tmp_path / "w.pt")
    assert torch.equal(load_weights(tmp_path / "w.pt")["loss"]["w"], torch.ones(2))
    torch.save({"x": 1}, tmp_path / "c.pt")
    with pytest.raises(ValueError, match="carries no checksum"):
        load_checkpoint(tmp_path / "c.pt")  # a checkpoint must be sealed


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_damaged_buffer_is_refused(tmp_path, capsys, damage):
    run = tmp_path / "run"
    Trainer(toy("maddpg", episodes=8), run).run()
    (bdir,) = list(run.glob("buffer-*"))
    files = sorted((p for p in (bdir / "data").rglob("*.memmap")), key=lambda p: p.stat().st_size)
    target = files[-1]
    data = bytearray(target.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
    else:
        data = data[: len(data) // 3]
    target.write_bytes(bytes(data))
    rc = main(["train", "--resume", str(run), "--episodes", "12", "--no-progress"])
    one_line_error(capsys, rc, f"replay buffer {bdir}")
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == 8  # nothing trained on it


def test_deleted_log_segment_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    Trainer(toy("maddpg", episodes=8), run).run()
    (run / "log.mcap").unlink()
    rc = main(["train", "--resume", str(run), "--episodes", "12", "--no-progress"])
    one_line_error(capsys, rc, "that the checkpoint continues is missing")


# ----------------------------------------------------------------------------- kill between buffer and checkpoint
_KILL_SCRIPT = """
import os, signal, sys
import torchrl_mgspa.training.trainer as T
real, calls = T.write_checkpoint, [0]
def hook(state, path):
    calls[0] += 1
    if calls[0] == {k}:  # the new buffer generation is on disk, its checkpoint not yet
        os.kill(os.getpid(), signal.{sig})
    return real(state, path)
T.write_checkpoint = hook
from torchrl_mgspa.cli import main
sys.exit(main({argv!r}))
"""


@pytest.mark.parametrize("algo", ["maddpg", "rmaac"])
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGINT"])
def test_kill_between_buffer_and_checkpoint_resumes_bit_for_bit(tmp_path, algo, sig):
    ref, run = tmp_path / "ref", tmp_path / "run"
    Trainer(toy(algo, episodes=16, checkpoint_every=4), ref).run()
    argv = ["train", "--algo", algo, *TOY_FLAGS, "--episodes", "16", "--checkpoint-every", "4", "--out", str(run)]
    # checkpoint 1 is the run's start, 2 episode 4, 3 episode 8: killed there
    r = subprocess.run([sys.executable, "-c", _KILL_SCRIPT.format(k=3, sig=sig, argv=argv)],
                       capture_output=True, text=True, timeout=600)
    if sig == "SIGKILL":
        assert r.returncode == -signal.SIGKILL
        assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == 4
        assert len(list(run.glob("buffer-*"))) == 2  # the new generation beside the checkpoint's own
    else:
        # the signal waits for the checkpoint being written, then training stops with one line
        assert r.returncode == 130, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "stopped by SIGINT after 8 episodes" in r.stderr
        assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == 8
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert same_params(ref, run)
    assert logged_episodes(run) == list(range(16))
    assert len(list(run.glob("buffer-*"))) == 1


_KILL_AT_END_SCRIPT = """
import os, signal, sys
import torchrl_mgspa.training.trainer as T
import torchrl_mgspa.loggers.mcap_logger as L
real = {target}
def hook(*a, **kw):
    out = real(*a, **kw) if {after} else None
    os.kill(os.getpid(), signal.SIGKILL)
{target} = hook
from torchrl_mgspa.cli import main
sys.exit(main({argv!r}))
"""


@pytest.mark.parametrize("target,after", [("T.Trainer.summary", False), ("L.MCAPLogger.finish", True)],
                         ids=["before-log-end", "before-summary"])
def test_kill_after_the_final_checkpoint_is_closed_by_resume(tmp_path, target, after):
    """Killed once every episode is trained and checkpointed, before summary.json: --resume closes the
    run (log end, summary) instead of refusing it as finished."""
    ref, run = tmp_path / "ref", tmp_path / "run"
    Trainer(toy("maddpg", episodes=8, checkpoint_every=4), ref).run()
    argv = ["train", "--algo", "maddpg", *TOY_FLAGS, "--episodes", "8", "--checkpoint-every", "4", "--out", str(run)]
    r = subprocess.run([sys.executable, "-c", _KILL_AT_END_SCRIPT.format(target=target, after=after, argv=argv)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == 8
    assert not (run / "summary.json").exists()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"
    assert same_params(ref, run)
    assert logged_episodes(run) == list(range(8))
    assert read_mcap(run).clean_close
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2  # now it is finished


# ----------------------------------------------------------------------------- Ctrl-C, killed before the first checkpoint
def test_ctrl_c_before_the_first_checkpoint_saves_and_resumes(tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    argv = ["train", "--algo", "maddpg", *TOY_FLAGS, "--episodes", "16", "--checkpoint-every", "500"]
    q = subprocess.Popen([sys.executable, "-m", "torchrl_mgspa.cli", *argv, "--out", str(run)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    Trainer(toy("maddpg", episodes=16, checkpoint_every=500), ref).run()
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and q.poll() is None:
        try:
            if len(read_mcap(run).episodes) >= 3:
                break
        except ValueError:  # not there yet, or its header is being written
            pass
        time.sleep(0.05)
    assert q.poll() is None, "the run ended before it could be interrupted"
    q.send_signal(signal.SIGINT)
    out, err = q.communicate(timeout=300)
    assert q.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "stopped by SIGINT" in err and f"mgspa train --resume {run}" in err
    done = load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"]
    assert 3 <= done < 16 and logged_episodes(run) == list(range(done))
    assert json.loads((run / "summary.json").read_text())["status"] == "interrupted"
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert same_params(ref, run) and logged_episodes(run) == list(range(16))


def test_killed_before_the_first_periodic_checkpoint_resumes_from_its_start(tmp_path, monkeypatch):
    ref, run = tmp_path / "ref", tmp_path / "run"
    Trainer(toy("rmaac", episodes=8, checkpoint_every=0), ref).run()
    _crash_after(monkeypatch, 3)
    with pytest.raises(_Crash):
        Trainer(toy("rmaac", episodes=8, checkpoint_every=0), run).run()
    monkeypatch.undo()
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == 0  # the start checkpoint
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert same_params(ref, run) and logged_episodes(run) == list(range(8))


def test_run_without_a_checkpoint_starts_again_from_its_start(tmp_path, capsys):
    ref, run = tmp_path / "ref", tmp_path / "run"
    Trainer(toy("maddpg", episodes=4), ref).run()
    run.mkdir()
    toy("maddpg", episodes=4).to_json(run / "config.json")  # killed while building, before any checkpoint
    (run / "log.mcap").write_bytes(b"\x89MCAP0\r\n")
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert "has no checkpoint" in capsys.readouterr().err
    assert same_params(ref, run) and logged_episodes(run) == list(range(4))


# ----------------------------------------------------------------------------- extending a run, flags with --resume
def test_resume_with_more_episodes_extends_the_run(tmp_path, capsys):
    ref, run = tmp_path / "ref", tmp_path / "run"
    Trainer(toy("rmaac", episodes=16), ref).run()
    Trainer(toy("rmaac", episodes=8), run).run()
    rc = main(["train", "--resume", str(run), "--no-progress"])
    one_line_error(capsys, rc, "the run is finished (8 episodes); give --episodes N with N > 8 to extend it")
    rc = main(["train", "--resume", str(run), "--episodes", "4", "--no-progress"])
    one_line_error(capsys, rc, "--episodes 4 is not more than the 8 episodes the run has trained")
    assert main(["train", "--resume", str(run), "--episodes", "16", "--no-progress", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 16
    assert TrainConfig.from_json(run / "config.json").episodes == 16
    assert same_params(ref, run) and logged_episodes(run) == list(range(16))


def test_update_record_names_the_state_adversaries_optimiser_apart_from_mpe_groups(tmp_path):
    # On simple_tag "adversary" is MPE's predator group; the update record's optimiser keys must not
    # reuse that name for the paper's state adversaries.
    run = tmp_path / "pp"
    Trainer(toy("rmaac", scenario="pp", episodes=4, checkpoint_every=0), run).run()
    ups = read_mcap(run).records("/train/update")
    assert ups and all(set(u["grad_norms"]) == set(u["learning_rates"]) == {"critic", "actor", "state_adversary"}
                       for u in ups)
    assert {k.split("__")[0] for k in ups[0]["critic_values"]} == {"adversary", "agent"}  # MPE's groups
    assert set(load_checkpoint(run / "checkpoint.pt")["optimizers"]) == {"critic", "actor", "state_adversary"}


def test_checkpoint_with_the_earlier_optimiser_key_resumes_bit_for_bit(tmp_path):
    # Checkpoints written before the rename keyed the state adversaries' optimiser "adversary".
    ref, run = tmp_path / "ref", tmp_path / "run"
    Trainer(toy("rmaac", episodes=16), ref).run()
    Trainer(toy("rmaac", episodes=8), run).run()
    ckpt = load_checkpoint(run / "checkpoint.pt")
    ckpt["optimizers"]["adversary"] = ckpt["optimizers"].pop("state_adversary")
    atomic_torch_save(ckpt, run / "checkpoint.pt")
    assert main(["train", "--resume", str(run), "--episodes", "16", "--no-progress"]) == 0
    assert same_params(ref, run) and logged_episodes(run) == list(range(16))


def test_resume_refuses_any_other_changed_flag(tmp_path, capsys):
    run = tmp_path / "run"
    Trainer(toy("maddpg", episodes=4), run).run()
    before = _tree_digest(run)
    for flags, name in [(["--lr", "0.5"], "--lr"), (["--seed", "3"], "--seed"),
                        (["--no-save-buffer"], "--no-save-buffer"), (["--algo", "rmaac"], "--algo"),
                        (["--out", str(tmp_path / "elsewhere")], "--out"), (["--epsilon", "0.2"], "--epsilon")]:
        rc = main(["train", "--resume", str(run), "--episodes", "8", *flags])
        one_line_error(capsys, rc, name)
    assert _tree_digest(run) == before
    # giving the run's own value changes nothing, so it is accepted, and so are the flags that only
    # drive the process (--test-episodes: the test after training, not part of the run's config)
    assert main(["train", "--resume", str(run), "--episodes", "8", "--lr", str(toy().lr), "--no-progress",
                 "--test-episodes", "0", "--threads", "1"]) == 0


# ----------------------------------------------------------------------------- one run per directory
def test_second_process_on_the_same_directory_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    first = Trainer(toy("maddpg", episodes=4), run)  # holds the lock until its run ends
    rc = main(["train", "--algo", "maddpg", *TOY_FLAGS, "--episodes", "4", "--out", str(run)])
    one_line_error(capsys, rc, "is in use by another training process")
    rc = main(["train", "--resume", str(run), "--no-progress"])
    one_line_error(capsys, rc, "is in use by another training process")
    first.run()
    assert logged_episodes(run) == list(range(4))


def test_second_os_process_is_refused(tmp_path):
    run = tmp_path / "run"
    first = Trainer(toy("maddpg", episodes=4), run)
    r = subprocess.run([sys.executable, "-m", "torchrl_mgspa.cli", "train", "--resume", str(run)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "in use by another training process" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    first.run()


@pytest.mark.parametrize("content", ["config.json", "log.mcap", "log-001.mcap", "checkpoint.pt"])
def test_out_refuses_a_directory_holding_a_run_or_a_log(tmp_path, capsys, content):
    run = tmp_path / "run"
    run.mkdir()
    (run / content).write_text("x")
    rc = main(["train", "--algo", "maddpg", *TOY_FLAGS, "--episodes", "4", "--out", str(run)])
    one_line_error(capsys, rc, "already holds a run; use --resume")
    assert sorted(p.name for p in run.iterdir() if p.name != ".lock") == [content]


# ----------------------------------------------------------------------------- a copied run
def test_copied_run_resumes_touching_only_itself(tmp_path, monkeypatch):
    ref, a, b = tmp_path / "ref", tmp_path / "a", tmp_path / "b"
    Trainer(toy("maddpg", episodes=12, checkpoint_every=4), ref).run()
    _crash_after(monkeypatch, 6)  # checkpoint at episode 4, episodes 4-5 logged after it
    with pytest.raises(_Crash):
        Trainer(toy("maddpg", episodes=12, checkpoint_every=4), a).run()
    monkeypatch.undo()
    shutil.copytree(a, b, symlinks=True)
    before = _tree_digest(a)
    assert main(["train", "--resume", str(b), "--no-progress"]) == 0
    assert _tree_digest(a) == before
    assert same_params(ref, b) and logged_episodes(b) == list(range(12))


# ----------------------------------------------------------------------------- disk full
def _enospc(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_disk_full_at_logger_start(tmp_path, capsys, monkeypatch):
    from torchrl_mgspa.loggers import MCAPLogger

    monkeypatch.setattr(MCAPLogger, "_create_experiment", _enospc)
    rc = main(["train", "--algo", "maddpg", *TOY_FLAGS, "--episodes", "4", "--out", str(tmp_path / "run")])
    one_line_error(capsys, rc, "(No space left on device); no checkpoint was written")


@pytest.mark.parametrize("where, episode", [("start", None), ("periodic", 0), ("final", 4), ("episode", 4),
                                            ("buffer", 0), ("summary", 8)])
def test_disk_full_stops_in_one_line_naming_the_checkpoint(tmp_path, capsys, monkeypatch, where, episode):
    import torchrl_mgspa.training.trainer as T

    run = tmp_path / "run"
    calls = {"ckpt": 0, "dump": 0, "ep": 0}
    real_ckpt, real_dump, real_log = T.write_checkpoint, T.dump_buffer, T.Trainer._log_episode

    def ckpt(state, path):
        calls["ckpt"] += 1  # 1: the start, 2: episode 4, 3: the final one (episode 8)
        if {"start": 1, "periodic": 2, "final": 3}.get(where) == calls["ckpt"]:
            _enospc()
        real_ckpt(state, path)

    def dump(buffer, directory):
        calls["dump"] += 1
        if where == "buffer" and calls["dump"] == 2:
            _enospc()
        return real_dump(buffer, directory)

    def log_episode(self, rec, *, flush=True):
        calls["ep"] += 1
        if where == "episode" and calls["ep"] == 7:
            _enospc()
        real_log(self, rec, flush=flush)

    monkeypatch.setattr(T, "write_checkpoint", ckpt)
    monkeypatch.setattr(T, "dump_buffer", dump)
    monkeypatch.setattr(T.Trainer, "_log_episode", log_episode)
    if where == "summary":
        real_write = Path.write_text
        monkeypatch.setattr(Path, "write_text", lambda self, *a, **k: _enospc() if self.name in ("summary.json", ".summary.json.tmp")
                            else real_write(self, *a, **k))
    rc = main(["train", "--algo", "maddpg", *TOY_FLAGS, "--episodes", "8", "--checkpoint-every", "4",
               "--out", str(run)])
    if episode is None:
        one_line_error(capsys, rc, "(No space left on device); no checkpoint was written")
        assert not (run / "checkpoint.pt").exists()
        return
    # the periodic checkpoint (or buffer) of episode 4 fails: the start's stays; the final one: episode 4's
    one_line_error(capsys, rc, f"(No space left on device); the last checkpoint {run / 'checkpoint.pt'} "
                               f"(episode {episode}) is intact")
    monkeypatch.undo()
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == episode


def _can_mount_tmpfs(path: Path) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


@pytest.mark.parametrize("size", ["2m", "16k"])
def test_real_full_disk_on_tmpfs(tmp_path, capsys, size):
    mnt = tmp_path / "mnt"
    if not _can_mount_tmpfs(mnt):
        pytest.skip("cannot mount a tmpfs here (not root)")
    try:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(mnt)], check=True)
        run = mnt / "run"
        rc = main(["train", "--algo", "maddpg", *TOY_FLAGS, "--episodes", "120", "--buffer-size", "4000",
                   "--checkpoint-every", "2", "--out", str(run)])
        line = one_line_error(capsys, rc, "No space left on device")
        if "no checkpoint was written" not in line:
            ep = int(line.split("(episode ")[1].split(")")[0])
            assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == ep
    finally:
        subprocess.run(["umount", "-l", str(mnt)])


# ----------------------------------------------------------------------------- inspect: one run at a time
def test_inspect_refuses_a_log_twice_and_logs_of_different_runs(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    Trainer(toy("maddpg", episodes=2, checkpoint_every=0), a).run()
    Trainer(toy("rmaac", episodes=2, checkpoint_every=0), b).run()
    for argv in (["inspect", str(a), str(a)], ["inspect", str(a), str(a / "log.mcap")]):
        one_line_error(capsys, main(argv), "is given twice")
    line = one_line_error(capsys, main(["inspect", str(a / "log.mcap"), str(b / "log.mcap")]),
                          "are logs of different runs")
    assert "algo" in line and "--compare" in line
    assert main(["inspect", str(a), str(b), "--compare", "--json"]) == 0
    summaries = json.loads(capsys.readouterr().out)
    assert [s["config"]["algo"] for s in summaries] == ["maddpg", "rmaac"]
    assert [s["episode_count"] for s in summaries] == [2, 2]


def test_non_finite_weights_are_refused_at_load(tmp_path, capsys):
    from torchrl_mgspa.training.checkpoint import write_checkpoint

    run = tmp_path / "run"
    Trainer(toy("maddpg", episodes=2, checkpoint_every=0), run).run()
    ckpt = load_checkpoint(run / "checkpoint.pt")
    key = next(k for k, v in ckpt["loss"].items() if v.is_floating_point())
    ckpt["loss"][key] = ckpt["loss"][key].clone().fill_(float("nan"))
    write_checkpoint(ckpt, run / "checkpoint.pt")  # a consistent checksum: only the values are wrong
    one_line_error(capsys, main(["eval", str(run), "--episodes", "1"]), "holds non-finite weights")
    one_line_error(capsys, main(["train", "--resume", str(run), "--episodes", "4", "--no-progress"]),
                   "holds non-finite weights")


def test_weights_file_keeps_networks_only_and_loads_across_estimator_layouts(tmp_path):
    """A weights file holds the networks; the value estimator's buffers (gamma) come from the config,
    so a file written under another estimator layout loads, and a missing network entry is refused."""
    from torchrl_mgspa.evaluation.protocol import LoadedRun
    from torchrl_mgspa.training.checkpoint import WEIGHTS_FILE, save_weights
    from torchrl_mgspa.training.build import build_components

    cfg = toy("rmaac")
    loss = build_components(cfg).loss
    save_weights(loss, tmp_path / "w", config=cfg, episodes_trained=0)
    data = torch.load(tmp_path / "w" / WEIGHTS_FILE, weights_only=True)
    assert not [k for k in data["loss"] if k.startswith(("target_", "_value_estimator."))]
    data["loss"]["_value_estimator.agent.gamma"] = torch.tensor(0.95)  # an older layout's entry
    atomic_torch_save(data, tmp_path / "w" / WEIGHTS_FILE)
    assert LoadedRun(tmp_path / "w").episodes_trained == 0
    del data["loss"][next(k for k in data["loss"] if "actor" in k)]
    atomic_torch_save(data, tmp_path / "w" / WEIGHTS_FILE)
    with pytest.raises(ValueError, match="does not fit the run's config.json"):
        LoadedRun(tmp_path / "w")
