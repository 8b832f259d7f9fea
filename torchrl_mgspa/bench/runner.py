"""Runs the jobs of a grid: resumable, failure-isolated, on a local process pool or on Ray.

Each job writes ``OUT/jobs/<job id>.json`` when it ends: ``{"status": "ok", "result": ...}`` or
``{"status": "error", "error": ..., "traceback": ...}``, with the package commit it ran at, the
versions of the stack, its wall time and its CPU time. A job whose file says ``ok`` for the same job is never
redone; a failed job is retried on the next invocation; a failure never stops the other jobs. The
runner starts the first job of the grid's order whose training jobs have all succeeded; a job whose
training failed is recorded as ``skipped``.

A training job writes its networks to ``OUT/<weights>/`` (``config.json`` + ``weights.pt``, readable
with ``torch.load(weights_only=True)``) and a compact learning curve and state-adversary probe series
into its record; evaluations read the weights, never the run directory. So ``jobs/`` and
``weights/`` are the whole store, and a copy of them (a repository clone) continues the grid. A
training job that was killed restarts from scratch: its half-written run directory is removed first.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from torchrl_mgspa.bench.grid import Job

__all__ = ["BACKENDS", "eval_arguments", "job_file", "package_commit", "read_record", "run_job", "run_jobs", "versions"]

BACKENDS = ("local", "ray")


def versions() -> dict[str, str]:
    """Versions of the stack a result was produced with (the same record the MCAP logs carry)."""
    from torchrl_mgspa.loggers import collect_versions

    return collect_versions()


def package_commit() -> dict[str, Any]:
    """The git commit of the package's source tree (``sha`` None outside a checkout) and whether the
    package's files differ from it (``dirty``): the code a result came from."""
    import subprocess

    src = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=30, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--", "."], capture_output=True,
                               text=True, timeout=30, check=True).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"sha": None, "dirty": None}
    return {"sha": sha, "dirty": dirty}


def job_file(out_dir: str | Path, job_id: str) -> Path:
    return Path(out_dir) / "jobs" / f"{job_id}.json"


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    os.replace(tmp, path)


def _curves(log_path: Path, episodes: int, points: int = 100) -> dict[str, Any]:
    """A training log reduced to what a report plots: the mean team reward per bin of episodes
    (``points`` bins) and the state-adversary probes (training.diagnostics)."""
    from torchrl_mgspa.loggers.reader import read_mcap

    log = read_mcap(log_path)
    eps = log.episodes
    per = max(1, episodes // points)
    teams: dict[str, list[float]] = {}
    for start in range(0, len(eps), per):
        chunk = eps[start:start + per]
        for team in chunk[0]["team_reward"]:
            teams.setdefault(team, []).append(sum(e["team_reward"][team] for e in chunk) / len(chunk))
    return {"episodes_per_point": per, "team_reward": teams,
            "state_adversary": log.records("/train/state_adversary")}


def _train(job: Job, out: Path) -> dict[str, Any]:
    import shutil

    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.checkpoint import save_weights
    from torchrl_mgspa.training.trainer import Trainer

    cfg = TrainConfig.from_dict(job.train)
    run_dir = out / job.run_dir
    if run_dir.exists():
        shutil.rmtree(run_dir)  # a killed job: restart from scratch, so the result is the uninterrupted one
    trainer = Trainer(cfg, run_dir, progress=False)
    summary = trainer.run()
    if summary.get("status") != "finished":
        # Trainer.run() returns normally when SIGINT/SIGTERM stops it early (it checkpoints and says
        # so); a grid row is a full run only, so this job is recorded as failed and rerun later.
        raise RuntimeError(f"training stopped early ({summary.get('status')!r} after "
                           f"{summary.get('episodes')} of {cfg.episodes} episodes)")
    result = {"summary": {k: v for k, v in summary.items() if k not in ("out_dir", "config", "checkpoint", "log")},
              "config": cfg.to_dict(), "log": job.run_dir + "/" + Path(summary["log"]).name}
    if job.weights:
        save_weights(trainer.parts.loss, out / job.weights, config=cfg, episodes_trained=trainer.episodes)
        result["weights"] = job.weights
    result["curve"] = _curves(Path(summary["log"]), cfg.episodes)
    return result


def eval_arguments(job: Job, out: str | Path) -> tuple[Path, dict[str, Any]]:
    """``(run, kwargs)`` of an eval job's :func:`~torchrl_mgspa.evaluation.evaluate` call (without its
    log and opponents): what a probe replaying the job's test from the store passes too."""
    out = Path(out)
    cond = job.condition or {}
    kwargs = dict(attack=cond["attack"], epsilon=cond.get("epsilon"), sigma=cond.get("sigma"), episodes=job.episodes,
                  seed=10_000 + job.seed, adversary_from=out / job.adversary_from if job.adversary_from else None,
                  attack_options=job.attack_options, num_envs=job.eval_envs)
    return out / (job.weights or job.run_dir), kwargs


def _eval(job: Job, out: Path) -> dict[str, Any]:
    from torchrl_mgspa.evaluation import evaluate

    log = out / job.log if job.log else None
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        if log.exists():
            log.unlink()  # a retried job rewrites its log
    run, kwargs = eval_arguments(job, out)
    if job.opponents_from is None:
        res = evaluate(run, log_path=log, **kwargs)
    else:
        # One test per team, that team's actors against the opponents' networks; a row per team keeps
        # the tested team's reward ("per_team" keeps every team's reward of each test).
        from torchrl_mgspa.evaluation import load_run

        groups = list(load_run(run).parts.specs)
        per_team = {}
        for g in groups:
            g_log = log.with_name(f"{log.stem}-{g}{log.suffix}") if log is not None else None
            if g_log is not None and g_log.exists():
                g_log.unlink()
            per_team[g] = evaluate(run, log_path=g_log, opponents_from=out / job.opponents_from, team=g, **kwargs)
        res = {**per_team[groups[0]], "teams": {g: per_team[g]["teams"][g] for g in groups}, "team": None,
               "per_team": {g: per_team[g]["teams"] for g in groups}}
    # Paths as the job names them (relative to the benchmark directory), not as this machine resolved them.
    res.update(run=job.weights or job.run_dir, adversary_from=job.adversary_from, log=job.log,
               opponents_from=job.opponents_from)
    return res


def _reference(job: Job, out: Path) -> dict[str, Any]:
    """A reference policy tested clean on the grid's test seeds: the untrained networks of a
    MADDPG run with the job's seed, uniform random actions, or (cn) the go-to-landmark controller."""
    import shutil

    from torchrl_mgspa.evaluation import evaluate
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.build import build_components
    from torchrl_mgspa.training.checkpoint import save_weights

    cfg = TrainConfig.from_dict(job.train)
    weights = out / job.weights
    if job.reference == "go-to-landmark":
        from torchrl_mgspa.evaluation.reference import write_go_to_landmark_run

        write_go_to_landmark_run(weights, config=cfg)
    else:
        import torch

        torch.manual_seed(cfg.seed)
        parts = build_components(cfg)  # seeded by the config: the networks a run of this seed starts from
        # Random actions use no network, but evaluate() reads the run's config (the env) from here.
        save_weights(parts.loss, weights, config=cfg, episodes_trained=0)
    run_dir = out / job.run_dir
    if run_dir.exists():
        shutil.rmtree(run_dir)
    res = evaluate(weights, attack="none", episodes=job.episodes, seed=10_000 + job.seed,
                   random_actions=job.reference == "random-actions", num_envs=job.eval_envs)
    res.update(run=job.weights, log=None, reference=job.reference)
    return res


def run_job(job: dict[str, Any], out_dir: str) -> dict[str, Any]:
    """Runs one job (a dict from :meth:`Job.to_dict`), writes and returns its record. Never raises.

    Top-level and dict-in/dict-out so that process pools and Ray can ship it.
    """
    import torch

    torch.set_num_threads(1)  # one core per job: the pool's workers are the parallelism
    j = Job.from_dict(job)
    t0, c0 = time.monotonic(), time.process_time()
    record: dict[str, Any] = {"id": j.id, "job": j.to_dict(), "commit": package_commit(), "versions": versions(),
                              "host_cpus": os.cpu_count()}
    out = Path(out_dir)
    try:
        result = {"train": _train, "eval": _eval, "ref": _reference}[j.kind](j, out)
        record.update(status="ok", result=result)
    except Exception as err:  # noqa: BLE001 - a failed job is recorded, the grid goes on
        record.update(status="error", error=f"{type(err).__name__}: {err}", traceback=traceback.format_exc())
    record["wall_s"] = round(time.monotonic() - t0, 3)
    # The job's own CPU time (this process runs one job at a time): unlike the wall time it does not
    # grow when other work shares the cores or the grid is paused.
    record["cpu_s"] = round(time.process_time() - c0, 3)
    _write_json(job_file(out_dir, j.id), record)
    return record


def read_record(out_dir: str | Path, job_id: str) -> dict[str, Any] | None:
    """The store's record of ``job_id`` when it is there, readable and ``ok``; else None."""
    path = job_file(out_dir, job_id)
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return rec if rec.get("status") == "ok" else None


def _load_done(out_dir: str | Path, job: Job) -> dict[str, Any] | None:
    rec = read_record(out_dir, job.id)
    if rec is None:
        return None
    if rec.get("job") != job.to_dict():
        return None  # the grid changed (other episodes, options): the old result is not this job's
    if job.kind in ("train", "ref") and job.weights and not (Path(out_dir) / job.weights / "weights.pt").is_file():
        return None  # its networks are gone: the evaluations that need them could not run
    return rec


# ------------------------------------------------------------------------------------------------ backends
class _Inline:
    """Runs each job in this process when it is submitted (``workers=1``)."""

    slots = 1

    def __init__(self, out_dir: str) -> None:
        self.out_dir, self.done = out_dir, []

    def submit(self, job: Job) -> None:
        self.done.append((job, run_job(job.to_dict(), self.out_dir)))

    def wait(self) -> list[tuple[Job, dict]]:
        done, self.done = self.done, []
        return done

    def close(self) -> None:
        pass


class _Pool:
    """A process pool of ``workers`` spawned interpreters (no forked torch/OpenMP state), reused."""

    def __init__(self, out_dir: str, workers: int) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.out_dir, self.slots = out_dir, workers
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        self.futures: dict[Any, Job] = {}

    def submit(self, job: Job) -> None:
        self.futures[self.pool.submit(run_job, job.to_dict(), self.out_dir)] = job

    def wait(self) -> list[tuple[Job, dict]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        done, _ = wait(list(self.futures), return_when=FIRST_COMPLETED)
        out = []
        for fut in done:
            j = self.futures.pop(fut)
            try:
                rec = fut.result()
            except BrokenProcessPool as err:  # a worker died (killed, out of memory): record, go on
                rec = {"id": j.id, "job": j.to_dict(), "status": "error", "error": f"worker died: {err}"}
                _write_json(job_file(self.out_dir, j.id), rec)
                self._renew()
            out.append((j, rec))
        return out

    def _renew(self) -> None:
        # A broken pool fails every later submit: start a fresh one for the jobs still to come.
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.pool.shutdown(wait=False, cancel_futures=True)
        for fut, j in list(self.futures.items()):
            self.futures.pop(fut)
            rec = {"id": j.id, "job": j.to_dict(), "status": "error", "error": "worker pool broke while it ran"}
            _write_json(job_file(self.out_dir, j.id), rec)
        self.pool = ProcessPoolExecutor(max_workers=self.slots, mp_context=multiprocessing.get_context("spawn"))

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray, which is not installed: pip install 'torchrl_mgspa[ray]'") from None
    return ray


class _Ray:
    """One Ray task per job (``num_cpus=1``); on a cluster OUT must be a shared filesystem."""

    slots = 1_000_000  # Ray queues the tasks; the cluster's CPUs are the parallelism

    def __init__(self, out_dir: str, address: str | None) -> None:
        self.ray = _import_ray()
        if not self.ray.is_initialized():
            # address=None starts a local Ray instance; "auto" or "ray://host:10001" joins a cluster.
            self.ray.init(address=address, ignore_reinit_error=True)
        self.remote = self.ray.remote(num_cpus=1)(run_job)
        self.out_dir, self.pending = out_dir, {}

    def submit(self, job: Job) -> None:
        self.pending[self.remote.remote(job.to_dict(), self.out_dir)] = job

    def wait(self) -> list[tuple[Job, dict]]:
        ready, _ = self.ray.wait(list(self.pending), num_returns=1)
        ref = ready[0]
        j = self.pending.pop(ref)
        try:
            rec = self.ray.get(ref)
        except Exception as err:  # noqa: BLE001 - the task itself died (node lost, ...)
            rec = {"id": j.id, "job": j.to_dict(), "status": "error", "error": f"ray task failed: {err}"}
            _write_json(job_file(self.out_dir, j.id), rec)
        return [(j, rec)]

    def close(self) -> None:
        pass


def run_jobs(
    jobs: Iterable[Job],
    out_dir: str | Path,
    *,
    backend: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    log: Callable[[str], None] | None = print,
) -> dict[str, dict[str, Any]]:
    """Runs a grid in its order, each job once the training jobs it needs have succeeded, skipping finished jobs.

    Args:
        jobs: the grid (:func:`~torchrl_mgspa.bench.grid.build_grid`).
        out_dir: the benchmark directory: job records (``jobs/``), weights and runs go there.

    Keyword Args:
        backend: ``"local"`` (process pool) or ``"ray"``.
        workers: local pool size (1 = in this process, one job after another).
        ray_address: Ray cluster address (``None``: a local Ray instance).
        log: called with one progress line per job (``None``: silent).

    Returns:
        ``{job id: record}`` with ``status`` ``ok``, ``error``, ``skipped`` or ``cached`` (done before).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1; got {workers!r}")
    if backend == "ray":
        _import_ray()  # fail before anything runs
    out = str(out_dir)
    jobs = list(jobs)
    ids = [j.id for j in jobs]
    if len(set(ids)) != len(ids):
        raise ValueError("job ids must be unique")
    records: dict[str, dict[str, Any]] = {}
    total = len(jobs)
    count = [0]

    def report(rec: dict) -> None:
        count[0] += 1
        if log is not None:
            extra = f" ({rec.get('wall_s', 0):.1f} s)" if "wall_s" in rec else ""
            err = f": {rec.get('error')}" if rec.get("status") in ("error", "skipped") else ""
            log(f"[{count[0]}/{total}] {rec.get('status')} {rec.get('id')}{extra}{err}")

    todo: list[Job] = []
    for j in jobs:
        done = _load_done(out, j)
        if done is not None:
            records[j.id] = {**done, "status": "cached", "cached_status": "ok"}
            report(records[j.id])
        else:
            todo.append(j)
    known = set(ids)
    ok = ("ok", "cached")
    if backend == "ray":
        executor = _Ray(out, ray_address)
    elif workers == 1:
        executor = _Inline(out)
    else:
        executor = _Pool(out, workers)
    running: set[str] = set()
    try:
        while todo or running:
            # Jobs whose training cannot succeed any more (failed, or not part of this grid) are skipped.
            for j in list(todo):
                bad = [n for n in j.needs if n not in known or (n in records and records[n]["status"] not in ok)]
                if bad:
                    rec = {"id": j.id, "job": j.to_dict(), "status": "skipped",
                           "error": f"needs training jobs that did not succeed: {bad}"}
                    _write_json(job_file(out, j.id), rec)
                    records[j.id] = rec
                    report(rec)
                    todo.remove(j)
            # Start the first ready jobs of the grid's order while a worker is free.
            for j in list(todo):
                if len(running) >= executor.slots:
                    break
                if all(n in records and records[n]["status"] in ok for n in j.needs):
                    todo.remove(j)
                    running.add(j.id)
                    executor.submit(j)
            if not running:
                break
            for j, rec in executor.wait():
                running.discard(j.id)
                records[j.id] = rec
                report(rec)
    finally:
        executor.close()
    return records
