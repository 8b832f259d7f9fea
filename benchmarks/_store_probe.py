"""What the store probes (const_shift.py, sensitivity.py and the dated records' probes) share: their
command line, the runs of the store they visit, a test replayed with its episodes kept, and their
record (machine, command, package commit and the rows), rewritten atomically after every row so that
a stopped probe keeps what it measured."""

from __future__ import annotations

import argparse
import json
import platform
import sys
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import torch

import torchrl_mgspa.evaluation.protocol as protocol
from torchrl_mgspa.bench.runner import package_commit
from torchrl_mgspa.training.checkpoint import atomic_write_text


def parse_args(description: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--store", default="benchmarks/results/core")
    p.add_argument("--scenarios", default="cc,cn,pd,ka,pp")
    p.add_argument("--out", required=True, help="JSON file: machine, command, package commit and the rows")
    return p.parse_args()


def stored_runs(store: Path, scenarios: Iterable[str], methods: Iterable[str],
                needs: Callable[[str], Iterable[str]]) -> Iterator[tuple[str, str, int]]:
    """``(scenario, method, seed)`` of every run with weights in the store and a record of each of the
    conditions ``needs(method)``."""
    for scen in scenarios:
        for method in methods:
            for w in sorted((store / "weights" / scen).glob(f"{method}-s*")):
                seed = int(w.name.rsplit("-s", 1)[1])
                if all((store / "jobs" / f"eval__{scen}__{method}__s{seed}__{c}.json").is_file() for c in needs(method)):
                    yield scen, method, seed


def recorded_evaluate(run_dir: Path, **kwargs) -> tuple[dict, list]:
    """``evaluate(run_dir, **kwargs)`` and its test episodes, each a rollout of shape ``(T,)``.

    The episodes are kept on their way to the scores by a module-level patch of ``play_episodes``
    rather than by a copy of evaluate's set-up, so the test is the grid's own; the caller checks the
    scores against the store's row."""
    rollouts: list = []
    original = protocol.play_episodes

    def recording(*args, **kw):
        for r in original(*args, **kw):
            rollouts.append(r)
            yield r

    protocol.play_episodes = recording
    try:
        result = protocol.evaluate(run_dir, **kwargs)
    finally:
        protocol.play_episodes = original
    return result, rollouts


def new_record(rows: list[dict]) -> dict:
    """A probe's record: the machine, the command, the package commit and ``rows`` (filled as it goes)."""
    return {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "command": " ".join(sys.argv),
            "commit": package_commit(), "rows": rows}


def run(description: str, methods: Iterable[str], needs: Callable[[str], Iterable[str]],
        probe: Callable[[Path, str, str, int], dict], show: Callable[[dict], None]) -> list[dict]:
    """Probes every stored run (one torch thread) and writes the record after each; returns the rows."""
    a = parse_args(description)
    store, out = Path(a.store), Path(a.out)
    torch.set_num_threads(1)
    rows: list[dict] = []
    record = new_record(rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    for scen, method, seed in stored_runs(store, a.scenarios.split(","), methods, needs):
        rows.append(probe(store, scen, method, seed))
        show(rows[-1])
        atomic_write_text(out, json.dumps(record, indent=1) + "\n")
    return rows
