"""Replays a store's clean test rows from its committed weights alone (``mgspa bench --replay-clean``).

A fresh clone has the store's job records and weights but none of the runs' checkpoints, buffers or
logs. Each finished ``clean`` test is run again from ``weights/`` with the arguments its record
names (episodes, test seed, envs side by side), and its mean reward per team is compared with the
committed row: the replay agrees when the difference is within one standard error of the row's test
episodes (``sqrt(var / episodes)``). Nothing in the store is written.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

__all__ = ["replay_clean_rows"]


def _clean_records(out: Path, job_ids: Iterable[str] | None) -> list[dict[str, Any]]:
    from torchrl_mgspa.bench.runner import read_record

    ids = [p.stem for p in sorted((out / "jobs").glob("eval__*__clean.json"))] if job_ids is None else \
        [j for j in job_ids if j.endswith("__clean")]
    records = [read_record(out, j) for j in ids]
    return [r for r in records if r is not None and r["job"].get("kind") == "eval"]


def replay_clean_rows(out_dir: str | Path, *, job_ids: Iterable[str] | None = None,
                      log: Callable[[str], None] | None = print) -> list[dict[str, Any]]:
    """Runs every finished clean test of the store at ``out_dir`` again (those among ``job_ids`` when
    given) and returns one entry per (test, team): ``id``, ``team``, ``stored``, ``replayed``,
    ``se`` (the stored row's standard error) and ``agrees`` (``|replayed - stored| <= se``)."""
    from torchrl_mgspa.bench.grid import Job
    from torchrl_mgspa.bench.runner import eval_arguments
    from torchrl_mgspa.evaluation import evaluate

    out = Path(out_dir)
    if not (out / "jobs").is_dir():
        raise ValueError(f"--out {out} holds no benchmark store (no jobs/ directory)")
    rows = []
    for rec in _clean_records(out, job_ids):
        job = rec["job"]
        run, kwargs = eval_arguments(Job.from_dict(job), out)  # the runner's own call, without its log
        res = evaluate(run, **kwargs)
        for team, stored in sorted(rec["result"]["teams"].items()):
            se = math.sqrt(stored["var_reward"] / job["episodes"])
            got = res["teams"][team]["mean_reward"]
            row = {"id": rec["id"], "team": team, "stored": stored["mean_reward"], "replayed": got, "se": se,
                   "agrees": abs(got - stored["mean_reward"]) <= se}
            rows.append(row)
            if log is not None:
                log(f"{rec['id']} [{team}]: stored {row['stored']:.4f}, replayed {got:.4f}, "
                    f"difference {got - row['stored']:+.4f} (standard error {se:.4f}): "
                    + ("agrees" if row["agrees"] else "DIFFERS"))
    return rows
