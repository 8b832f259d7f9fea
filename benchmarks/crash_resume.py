"""Randomised kill-and-resume test of ``mgspa train`` (issue 18): every crash resumes to the same run.

For each kill point a short ``mgspa train`` (checkpoints every ``--checkpoint-every`` episodes, the
replay buffer saved, the MCAP log) is started in a fresh directory and sent a signal (SIGKILL, or
SIGINT / SIGTERM, which the trainer turns into a clean stop) at a time drawn uniformly over the
run's life from half its start-up on (measured by an uninterrupted reference run of the same
config), so points can fall in the start-up, between episodes, inside update rounds or inside a
checkpoint or log write; the record does not say which, and short writes are rarely hit. With
``--targeted``, further points are aimed INSIDE every write the trainer makes (:data:`WRITE_SITES`):
for each write site and algorithm that makes it, one call of that site is drawn at random among the
calls the reference run made, and the signal is sent from inside that call (halfway through the
file's bytes where the site writes a file). The run is then continued with ``mgspa train --resume RUN`` (or, when the kill came before ``config.json`` was
written, with the original command on the same ``--out``) until it finishes, and checked:

* the resumed process exits 0 (or, when the signal came after the final checkpoint, refuses in one
  line that the run is finished, exit 2) and the MCAP log reads back with torchrl_mgspa's reader, closed
  cleanly, with every episode 0..N-1 logged exactly once;
* the checkpoint loads (checksum, ``weights_only``) and its counters say N episodes;
* its parameters are bit-identical to the uninterrupted reference run (the same computation
  replayed: a resume must not change a number).

A kill point whose run had already finished before the signal is not counted; more points are
drawn until ``--kills`` have landed. The record (JSON) lists every point and the totals. A rerun with
the same ``--seed`` draws the same algorithms, signals and fractions of the run's life; the seconds
follow the reference runs' measured times.

Examples (the records in docs/records/)::

    python benchmarks/crash_resume.py --kills 20 --seed 0 --out docs/records/2026-12-19/crash_resume.json
    python benchmarks/crash_resume.py --kills 4 --targeted --seed 1 --out docs/records/2026-12-20/crash_resume_targeted.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["main"]

#: the short run: mpe2 CN, networks of 16 hidden units, an update round every 50 frames
TRAIN_FLAGS = ["--scenario", "cn", "--warmup-frames", "50", "--batch-size", "32", "--iterations", "2",
               "--hidden", "16", "--buffer-size", "2000", "--frames-per-update", "50", "--no-progress",
               "--test-episodes", "0"]
SIGNALS = {"KILL": signal.SIGKILL, "INT": signal.SIGINT, "TERM": signal.SIGTERM}

#: where ``--targeted`` aims: every write the trainer makes, and the moments between two writes that
#: must agree (buffer generation / checkpoint / removal of the old generation)
WRITE_SITES = {
    "config-before-rename": "config.json's temporary file written, not yet renamed",
    "buffer-data-before-meta": "a buffer generation's memmap data written, its meta.json not yet",
    "buffer-before-checkpoint": "a buffer generation renamed into place, its checkpoint not yet written",
    "checkpoint-half-written": "half of checkpoint.pt's temporary file written",
    "checkpoint-before-rename": "checkpoint.pt's temporary file complete, not yet renamed",
    "stale-buffers-before-removal": "a checkpoint written, the generation it replaces not yet removed",
    "snapshot-half-written": "half of an adversary snapshot's temporary file written (RMAAC)",
    "log-flush-half-written": "half of an MCAP chunk written to log.mcap",
    "before-summary": "the final checkpoint written, the log's end and summary.json not yet",
    "log-finished-before-summary": "the log's end written, summary.json (the mark of a finished run) not yet",
}


def _install_write_hooks(spec: dict) -> None:
    """In a forked child, before ``cli_main``: counts the calls of every write site (``spec["mode"] ==
    "count"``, written to ``spec["counts"]``) or sends ``spec["signal"]`` from inside call
    ``spec["k"]`` of site ``spec["site"]``. The hooks wrap the package's own functions and change no
    number the run computes."""
    import tensordict

    import torchrl_mgspa.loggers.mcap_logger as mcap_mod
    import torchrl_mgspa.training.checkpoint as ck
    import torchrl_mgspa.training.trainer as tr

    counts = {site: 0 for site in WRITE_SITES}

    def hit(site: str) -> bool:
        """Counts a call of ``site``; True when it is the one to signal from."""
        counts[site] += 1
        if spec["mode"] == "count":  # at every call: the child ends in os._exit, which runs no atexit
            Path(spec["counts"]).write_text(json.dumps(counts))
        return spec["mode"] == "kill" and spec["site"] == site and counts[site] == spec["k"]

    def fire() -> None:
        Path(spec["fired"]).write_text(spec["site"])  # the record's proof that the point was reached
        os.kill(os.getpid(), spec["signal"])  # SIGKILL ends here; SIGINT/SIGTERM reach the trainer's handler

    if spec["mode"] == "count":
        Path(spec["counts"]).write_text(json.dumps(counts))

    real_replace = os.replace

    def replace(src, dst, *a, **kw):
        name = Path(dst).name
        if name == "config.json" and hit("config-before-rename"):
            fire()
        if name == "checkpoint.pt" and hit("checkpoint-before-rename"):
            fire()
        real_replace(src, dst, *a, **kw)
        if name.startswith("buffer-") and hit("buffer-before-checkpoint"):
            fire()

    os.replace = replace  # the trainer and the checkpoint module share the os module

    real_fdopen = os.fdopen

    def fdopen(fd, *a, **kw):
        f = real_fdopen(fd, *a, **kw)
        target = os.readlink(f"/proc/self/fd/{fd}") if os.path.exists(f"/proc/self/fd/{fd}") else ""
        site = ("checkpoint-half-written" if "/.checkpoint.pt." in target else
                "snapshot-half-written" if "/adversary_snapshots/.ep" in target else None)
        if site is None or not hit(site):
            return f

        class Half:  # writes half, signals, then writes the rest (if still alive)
            def write(self, data):
                data = bytes(data)
                f.write(data[: len(data) // 2])
                f.flush()
                fire()
                return f.write(data[len(data) // 2:]) + len(data) // 2

            def __getattr__(self, n):
                return getattr(f, n)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                f.close()

        return Half()

    ck.os.fdopen = fdopen

    real_memmap = tensordict.TensorDict.memmap

    def memmap(self, prefix=None, *a, **kw):
        out = real_memmap(self, prefix, *a, **kw)
        if prefix is not None and Path(prefix).parent.name.startswith(".buffer-") and hit("buffer-data-before-meta"):
            fire()
        return out

    tensordict.TensorDict.memmap = memmap

    def signal_around(owner, name: str, site: str, *, after: bool) -> None:
        """Wraps method ``name`` of ``owner``: signals at entry (or right after it returns) on the drawn call."""
        real = getattr(owner, name)

        def wrapped(self, *a, **kw):
            if not after and hit(site):
                fire()
            out = real(self, *a, **kw)
            if after and hit(site):
                fire()
            return out

        setattr(owner, name, wrapped)

    signal_around(tr.Trainer, "_remove_stale_buffers", "stale-buffers-before-removal", after=False)
    signal_around(tr.Trainer, "summary", "before-summary", after=False)
    signal_around(mcap_mod.MCAPLogger, "finish", "log-finished-before-summary", after=True)

    class LogFile:  # the log's file, as the logger opens it; armed, its next write is cut in two
        def __init__(self, f):
            self._f, self.armed = f, False

        def write(self, data):
            if not self.armed:
                return self._f.write(data)
            self.armed = False
            data = bytes(data)
            n = self._f.write(data[: len(data) // 2])
            self._f.flush()
            fire()
            return n + self._f.write(data[len(data) // 2:])

        def __getattr__(self, n):
            return getattr(self._f, n)

    mcap_mod.open = lambda *a, **kw: LogFile(open(*a, **kw))  # shadows the builtin in that module only
    real_flush = mcap_mod.MCAPLogger._flush_locked

    def flush_locked(self):
        if hit("log-flush-half-written"):
            self._file.armed = True
        return real_flush(self)

    mcap_mod.MCAPLogger._flush_locked = flush_locked


def _train_argv(algo: str, episodes: int, checkpoint_every: int, out: Path) -> list[str]:
    return ["train", *TRAIN_FLAGS, "--algo", algo, "--episodes", str(episodes),
            "--checkpoint-every", str(checkpoint_every), "--out", str(out)]


class _Process:
    """``mgspa ARGV`` in its own process, its stdout and stderr in ``log``.

    ``fork``: a child of this process, which has imported the training stack once, calls
    ``torchrl_mgspa.cli.main(ARGV)`` and exits with its status (what the ``mgspa`` script does, less the
    imports, which take most of a short run's life on a busy machine). ``exec``: a fresh interpreter.
    """

    def __init__(self, argv: list[str], log: Path, mode: str, hooks: dict | None = None) -> None:
        self.log = log
        self.returncode: int | None = None
        if mode == "exec":
            with open(log, "w") as f:
                self._popen = subprocess.Popen([sys.executable, "-m", "torchrl_mgspa.cli", *argv], stdout=f,
                                               stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
            self.pid = self._popen.pid
            return
        self._popen = None
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child: never returns into the caller's code
            rc = 1
            try:
                fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                signal.signal(signal.SIGINT, signal.default_int_handler)
                if hooks is not None:
                    _install_write_hooks(hooks)
                from torchrl_mgspa.cli import main as cli_main

                rc = int(cli_main(argv) or 0)
            except SystemExit as err:
                rc = err.code if isinstance(err.code, int) else 1
            except BaseException:  # noqa: BLE001 - what a crashed CLI would print
                import traceback

                traceback.print_exc()
                rc = 1
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(rc)
        self.pid = pid

    def poll(self) -> int | None:
        if self.returncode is None:
            if self._popen is not None:
                self.returncode = self._popen.poll()
            else:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
                if pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.01)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        os.kill(self.pid, sig)

    def output_tail(self) -> str:
        try:
            lines = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return lines[-1][:300] if lines else ""


def _params(run: Path) -> dict:
    from torchrl_mgspa.training.checkpoint import load_checkpoint

    return load_checkpoint(run / "checkpoint.pt")["loss"]


def _state(run: Path) -> dict:
    """What the killed run left: config, the checkpoint's episode count, the episodes its log holds."""
    from torchrl_mgspa.loggers import read_mcap
    from torchrl_mgspa.training.checkpoint import load_checkpoint

    state: dict = {"config": (run / "config.json").is_file()}
    try:
        state["checkpoint_episodes"] = load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"]
    except ValueError as err:
        state["checkpoint_episodes"] = None
        state["checkpoint_note"] = str(err)[:200]
    try:
        state["logged_episodes"] = len(read_mcap(run).episodes) if any(run.glob("*.mcap")) else 0
    except Exception as err:  # noqa: BLE001 - recorded: the resume must cope with what the kill left
        state["logged_episodes"] = None
        state["log_note"] = f"{type(err).__name__}: {err}"[:200]
    return state


def _check(run: Path, episodes: int, ref_params: dict) -> dict:
    import torch

    from torchrl_mgspa.loggers import read_mcap
    from torchrl_mgspa.training.checkpoint import load_checkpoint

    res: dict = {}
    try:
        log = read_mcap(run)
        logged = [e["episode"] for e in log.episodes]
        res["log_readable"] = True
        res["log_clean_close"] = bool(log.clean_close)
        res["episodes_exactly_once"] = logged == list(range(episodes))
        if not res["episodes_exactly_once"]:
            res["logged"] = logged
    except Exception as err:  # noqa: BLE001
        res.update(log_readable=False, log_note=f"{type(err).__name__}: {err}"[:300])
    try:
        ckpt = load_checkpoint(run / "checkpoint.pt")
        res["checkpoint_loads"] = True
        res["episodes_completed"] = ckpt["counters"]["episodes"]
        p = ckpt["loss"]
        res["params_bit_identical"] = p.keys() == ref_params.keys() and all(torch.equal(p[k], ref_params[k]) for k in p)
    except ValueError as err:
        res.update(checkpoint_loads=False, checkpoint_note=str(err)[:300])
    res["ok"] = bool(res.get("log_readable") and res.get("log_clean_close") and res.get("episodes_exactly_once")
                     and res.get("checkpoint_loads") and res.get("episodes_completed") == episodes
                     and res.get("params_bit_identical"))
    return res


def _resume_and_check(point: dict, proc: _Process, run: Path, algo: str, args, ref_params: dict, work: Path) -> dict:
    """After the signal: records what the killed run left, resumes it to the end and checks it."""
    t0 = time.monotonic()
    n = point["point"]
    point.update(landed=True, killed_rc=proc.returncode, at_kill=_state(run), killed_output_tail=proc.output_tail())
    if (run / "config.json").is_file():
        argv2 = ["train", "--resume", str(run), "--no-progress", "--test-episodes", "0"]
        point["resumed_with"] = "--resume"
    else:  # killed before the run existed: the same command again (the directory holds no run)
        argv2 = _train_argv(algo, args.episodes, args.checkpoint_every, run)
        point["resumed_with"] = "the original command"
    again = _Process(argv2, work / f"run-{n:02d}-resume.txt", args.launch)
    point["resume_rc"] = again.wait()
    tail = again.log.read_text(errors="replace")[-1000:]
    if again.returncode != 0:
        point["resume_output_tail"] = tail
    # A signal in the last moments (after the final checkpoint) leaves a finished run: then the
    # right answer to --resume is the one-line refusal "the run is finished", exit 2.
    finished = point["at_kill"].get("checkpoint_episodes") == args.episodes
    point["finished_at_kill"] = finished
    resumed_ok = again.returncode == 0 or (finished and again.returncode == 2 and "the run is finished" in tail)
    point.update(_check(run, args.episodes, ref_params))
    point["ok"] = point["ok"] and resumed_ok
    point["wall_s"] = round(time.monotonic() - t0, 2)
    where = point.get("site", f"at {point.get('t_kill_s', 0):6.2f} s")
    print(f"point {n:2d} {algo:7s} {point['signal']:7s} {where}: "
          f"{'ok' if point['ok'] else 'FAILED'} (at kill: {point['at_kill']})", file=sys.stderr, flush=True)
    return point


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="kill points that must land inside a run")
    ap.add_argument("--seed", type=int, default=0, help="seeds the kill times, algorithms and signals")
    ap.add_argument("--algos", default="maddpg,rmaac", help="comma-separated; kill point i trains algos[i %% n]")
    ap.add_argument("--signals", default="KILL,KILL,INT,TERM",
                    help="comma-separated of KILL, INT, TERM; each point draws one (repeat one to weight it)")
    ap.add_argument("--episodes", type=int, default=12, help="episodes of the short run")
    ap.add_argument("--checkpoint-every", type=int, default=2, help="episodes between checkpoints")
    ap.add_argument("--launch", choices=("fork", "exec"), default="fork",
                    help="fork: each run is a child of this process, which imported the training stack once "
                         "(the start-up is then the run's own: building envs and networks); exec: a fresh "
                         "`python -m torchrl_mgspa.cli` per run (every point pays the imports)")
    ap.add_argument("--targeted", action="store_true",
                    help="also one point inside each write site of WRITE_SITES, per algorithm that makes it "
                         "(needs --launch fork)")
    ap.add_argument("--workdir", default=None, help="where the runs go (default: a temporary directory, removed)")
    ap.add_argument("--out", default=None, help="write the JSON record here (it is printed too)")
    args = ap.parse_args(argv)
    if args.kills < (0 if args.targeted else 1) or args.episodes < 2 or args.checkpoint_every < 1:
        ap.error("--kills >= 1 (>= 0 with --targeted), --episodes >= 2 and --checkpoint-every >= 1")
    if args.targeted and args.launch != "fork":
        ap.error("--targeted needs --launch fork (the write hooks are installed in the forked child)")
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    sigs = [s.strip().upper() for s in args.signals.split(",") if s.strip()]
    if not algos or any(s not in SIGNALS for s in sigs) or not sigs:
        ap.error(f"--signals takes {', '.join(SIGNALS)}; --algos at least one algorithm")
    if args.out:
        from torchrl_mgspa.cli.paths import check_file

        try:
            check_file("--out", args.out)
        except Exception as err:  # noqa: BLE001 - CLIError: one line, exit 2
            print(f"crash_resume.py: error: {err}", file=sys.stderr)
            return 2
    rng = random.Random(args.seed)
    own_tmp = args.workdir is None
    work = Path(tempfile.mkdtemp(prefix="crash-resume-") if own_tmp else args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    if args.launch == "fork":  # imported once, here; every child starts from this state
        os.environ["OMP_NUM_THREADS"] = "1"
        import torch

        import torchrl_mgspa.cli.train  # noqa: F401
        import torchrl_mgspa.envs  # noqa: F401
        import torchrl_mgspa.training.trainer  # noqa: F401
    t_start = time.monotonic()
    refs: dict[str, dict] = {}
    try:
        for algo in algos:  # the uninterrupted runs: their parameters and how long a run lives
            ref = work / f"ref-{algo}"
            t0 = time.monotonic()
            counts = work / f"ref-{algo}.calls.json"
            proc = _Process(_train_argv(algo, args.episodes, args.checkpoint_every, ref), work / f"ref-{algo}.txt",
                            args.launch, hooks={"mode": "count", "counts": str(counts)} if args.targeted else None)
            t_config = None
            while proc.poll() is None:  # when the run's directory appears: the end of the start-up
                if t_config is None and (ref / "config.json").is_file():
                    t_config = time.monotonic() - t0
                time.sleep(0.02)
            wall = time.monotonic() - t0
            if proc.returncode != 0:
                print(proc.log.read_text()[-3000:], file=sys.stderr)
                raise SystemExit(f"the reference {algo} run failed (exit {proc.returncode})")
            refs[algo] = {"wall_s": wall, "config_s": t_config or 0.0, "params": _params(ref),
                          "write_calls": json.loads(counts.read_text()) if args.targeted else {}}
        points = []
        drawn = 0
        while sum(p["landed"] for p in points) < args.kills and drawn < 3 * args.kills:
            algo = algos[drawn % len(algos)]
            sig = rng.choice(sigs)
            # over the run's life from half its start-up (imports) on: some points before the run
            # directory exists, most inside the training, its checkpoints and its log writes
            t_kill = rng.uniform(0.5 * refs[algo]["config_s"], refs[algo]["wall_s"])
            run = work / f"run-{drawn:02d}"
            point = {"point": drawn, "algo": algo, "signal": f"SIG{sig}", "t_kill_s": round(t_kill, 3)}
            drawn += 1
            t0 = time.monotonic()
            proc = _Process(_train_argv(algo, args.episodes, args.checkpoint_every, run), work / f"run-{drawn - 1:02d}.txt",
                            args.launch)
            if proc.wait(timeout=t_kill) is not None:  # finished before the signal: this point did not land
                point.update(landed=False, first_rc=proc.returncode)
                points.append(point)
                shutil.rmtree(run, ignore_errors=True)
                continue
            proc.send_signal(SIGNALS[sig])
            proc.wait()
            points.append(_resume_and_check(point, proc, run, algo, args, refs[algo]["params"], work))
            shutil.rmtree(run, ignore_errors=True)
        if args.targeted:  # one point inside each write site, at a call drawn among the reference's
            for site in WRITE_SITES:
                for algo in algos:
                    calls = refs[algo]["write_calls"].get(site, 0)
                    if not calls:
                        continue  # e.g. adversary snapshots in MADDPG
                    sig = rng.choice(sigs)
                    k = rng.randint(1, calls)
                    run = work / f"run-{drawn:02d}"
                    fired = work / f"run-{drawn:02d}.fired"
                    point = {"point": drawn, "algo": algo, "signal": f"SIG{sig}", "site": site, "call": k,
                             "calls_in_reference": calls}
                    proc = _Process(_train_argv(algo, args.episodes, args.checkpoint_every, run),
                                    work / f"run-{drawn:02d}.txt", args.launch,
                                    hooks={"mode": "kill", "site": site, "k": k, "signal": SIGNALS[sig],
                                           "fired": str(fired)})
                    drawn += 1
                    t0 = time.monotonic()
                    proc.wait()
                    if not fired.is_file():  # the call was not reached: not counted
                        point.update(landed=False, first_rc=proc.returncode)
                        points.append(point)
                    else:
                        points.append(_resume_and_check(point, proc, run, algo, args, refs[algo]["params"], work))
                    points[-1]["wall_s"] = round(time.monotonic() - t0, 2)
                    shutil.rmtree(run, ignore_errors=True)
    finally:
        if own_tmp:
            shutil.rmtree(work, ignore_errors=True)
    landed = [p for p in points if p["landed"]]
    import torch

    record = {
        "command": "python benchmarks/crash_resume.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "train_command": "mgspa " + " ".join(_train_argv("ALGO", args.episodes, args.checkpoint_every, Path("RUN"))),
        "args": vars(args),
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "python": platform.python_version(), "torch": torch.__version__},
        "reference_wall_s": {a: round(r["wall_s"], 2) for a, r in refs.items()},
        "reference_startup_s": {a: round(r["config_s"], 2) for a, r in refs.items()},
        "reference_write_calls": {a: r["write_calls"] for a, r in refs.items()} if args.targeted else None,
        "write_sites": WRITE_SITES if args.targeted else None,
        "by_site": ({site: [p["ok"] for p in points if p.get("site") == site and p["landed"]] for site in WRITE_SITES}
                    if args.targeted else None),
        "kills": len(landed),
        "drawn": len(points),
        "missed_finished_before_signal": len(points) - len(landed),
        "all_ok": (bool(landed) and sum("site" not in p for p in landed) >= args.kills and all(p["ok"] for p in landed)
                   and (not args.targeted or all(any(p.get("site") == site for p in landed) for site in WRITE_SITES))),
        "failed": [p["point"] for p in landed if not p["ok"]],
        "by_signal": {s: sum(p["signal"] == s for p in landed) for s in sorted({p["signal"] for p in landed})},
        "with_checkpoint_at_kill": sum(p["at_kill"].get("checkpoint_episodes") is not None for p in landed),
        "before_config_at_kill": sum(not p["at_kill"]["config"] for p in landed),
        "finished_at_kill": sum(p.get("finished_at_kill", False) for p in landed),
        "wall_s": round(time.monotonic() - t_start, 1),
        "points": points,
    }
    text = json.dumps(record, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(json.dumps({k: v for k, v in record.items() if k != "points"}))
    return 0 if record["all_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
