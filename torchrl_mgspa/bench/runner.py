"""Runs the jobs of a grid: resumable, failure-isolated, on a local process pool or on Ray.

Each job writes ``OUT/jobs/<job id>.json`` when it ends: ``{"status": "ok", "result": ...}`` or
``{"status": "error", "error": ..., "traceback": ...}``. A job whose file says ``ok`` is never
redone; a failed job is retried on the next invocation; a failure never stops the other jobs.
Evaluation jobs run after every training job they need has succeeded (stage 1: training, stage 2:
evaluation); an evaluation whose training failed is recorded as ``skipped``.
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

__all__ = ["BACKENDS", "job_file", "run_job", "run_jobs", "versions"]

BACKENDS = ("local", "ray")


def versions() -> dict[str, str]:
    """Versions of the stack a result was produced with (the same record the MCAP logs carry)."""
    from torchrl_mgspa.loggers import collect_versions

    return collect_versions()


def job_file(out_dir: str | Path, job_id: str) -> Path:
    return Path(out_dir) / "jobs" / f"{job_id}.json"


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    os.replace(tmp, path)


def _train(job: Job) -> dict[str, Any]:
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.trainer import Trainer

    cfg = TrainConfig.from_dict(job.train)
    run_dir = Path(job.run_dir)
    # An interrupted training job continues from its last checkpoint (Trainer's own resume).
    resume = (run_dir / "checkpoint.pt").is_file() and (run_dir / "config.json").is_file()
    summary = Trainer(cfg, run_dir, progress=False, resume=resume).run()
    return {"summary": summary, "config": cfg.to_dict(), "log": summary.get("log")}


def _eval(job: Job) -> dict[str, Any]:
    from torchrl_mgspa.evaluation import evaluate

    cond = job.condition or {}
    log = Path(job.log) if job.log else None
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        if log.exists():
            log.unlink()  # a retried job rewrites its log
    res = evaluate(job.run_dir, attack=cond["attack"], epsilon=cond.get("epsilon"), sigma=cond.get("sigma"),
                   episodes=job.episodes, seed=10_000 + job.seed, adversary_from=job.adversary_from,
                   log_path=log, attack_options=job.attack_options)
    return res


def run_job(job: dict[str, Any], out_dir: str) -> dict[str, Any]:
    """Runs one job (a dict from :meth:`Job.to_dict`), writes and returns its record. Never raises.

    Top-level and dict-in/dict-out so that process pools and Ray can ship it.
    """
    import torch

    torch.set_num_threads(1)  # one core per job: the pool's workers are the parallelism
    j = Job.from_dict(job)
    t0 = time.monotonic()
    record: dict[str, Any] = {"id": j.id, "job": j.to_dict(), "versions": versions(), "host_cpus": os.cpu_count()}
    try:
        result = _train(j) if j.kind == "train" else _eval(j)
        record.update(status="ok", result=result)
    except Exception as err:  # noqa: BLE001 - a failed job is recorded, the grid goes on
        record.update(status="error", error=f"{type(err).__name__}: {err}", traceback=traceback.format_exc())
    record["wall_s"] = round(time.monotonic() - t0, 3)
    _write_json(job_file(out_dir, j.id), record)
    return record


def _load_done(out_dir: str | Path, job: Job) -> dict[str, Any] | None:
    path = job_file(out_dir, job.id)
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if rec.get("status") != "ok":
        return None
    if rec.get("job") != job.to_dict():
        return None  # the grid changed (other episodes, options): the old result is not this job's
    return rec


# ------------------------------------------------------------------------------------------------ backends
def _local_executor(workers: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn: a clean interpreter per worker (no forked torch/OpenMP state); workers are reused.
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def _run_local(jobs: Sequence[Job], out_dir: str, workers: int, report: Callable[[dict], None]) -> list[dict]:
    if workers == 1:
        out = []
        for j in jobs:
            rec = run_job(j.to_dict(), out_dir)
            report(rec)
            out.append(rec)
        return out
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    out = []
    with _local_executor(workers) as pool:
        futures = {pool.submit(run_job, j.to_dict(), out_dir): j for j in jobs}
        for fut in as_completed(futures):
            j = futures[fut]
            try:
                rec = fut.result()
            except BrokenProcessPool as err:  # a worker died (killed, out of memory): record, go on
                rec = {"id": j.id, "job": j.to_dict(), "status": "error", "error": f"worker died: {err}"}
                _write_json(job_file(out_dir, j.id), rec)
            report(rec)
            out.append(rec)
    return out


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray, which is not installed: pip install 'torchrl_mgspa[ray]'") from None
    return ray


def _run_ray(jobs: Sequence[Job], out_dir: str, address: str | None, report: Callable[[dict], None]) -> list[dict]:
    ray = _import_ray()
    if not ray.is_initialized():
        # address=None starts a local Ray instance; "auto" or "ray://host:10001" joins a cluster.
        ray.init(address=address, ignore_reinit_error=True)
    remote = ray.remote(num_cpus=1)(run_job)
    # On a cluster OUT must be a shared filesystem: each job writes its record and run there.
    pending = {remote.remote(j.to_dict(), out_dir): j for j in jobs}
    out = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        ref = ready[0]
        j = pending.pop(ref)
        try:
            rec = ray.get(ref)
        except Exception as err:  # noqa: BLE001 - the task itself died (node lost, ...)
            rec = {"id": j.id, "job": j.to_dict(), "status": "error", "error": f"ray task failed: {err}"}
            _write_json(job_file(out_dir, j.id), rec)
        report(rec)
        out.append(rec)
    return out


def run_jobs(
    jobs: Iterable[Job],
    out_dir: str | Path,
    *,
    backend: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    log: Callable[[str], None] | None = print,
) -> dict[str, dict[str, Any]]:
    """Runs a grid in two stages (training, then evaluation), skipping finished jobs.

    Args:
        jobs: the grid (:func:`~torchrl_mgspa.bench.grid.build_grid`).
        out_dir: where job records (``jobs/``) and runs go.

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

    for stage in ("train", "eval"):
        todo = []
        for j in (x for x in jobs if x.kind == stage):
            done = _load_done(out, j)
            if done is not None:
                records[j.id] = {**done, "status": "cached", "cached_status": "ok"}
                report(records[j.id])
                continue
            failed = [n for n in j.needs if n in records and records[n]["status"] not in ("ok", "cached")]
            missing = [n for n in j.needs if n not in records]
            if failed or missing:
                rec = {"id": j.id, "job": j.to_dict(), "status": "skipped",
                       "error": f"needs training jobs that did not succeed: {failed + missing}"}
                _write_json(job_file(out, j.id), rec)
                records[j.id] = rec
                report(rec)
                continue
            todo.append(j)
        if not todo:
            continue
        if backend == "ray":
            done_recs = _run_ray(todo, out, ray_address, report)
        else:
            done_recs = _run_local(todo, out, workers, report)
        for rec in done_recs:
            records[rec["id"]] = rec
    return records
