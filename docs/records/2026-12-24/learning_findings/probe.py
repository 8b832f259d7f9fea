"""The learning check's findings, seed by seed: does each seed's trained team beat its untrained networks?

docs/results.md's learning check compares a run with the untrained networks of the same seed over
seeds (paired by seed, Student-t, n = 3). This probe asks the same question inside each seed. It
replays the two tests the check compares, from the store's weights and with the grid's own arguments
(400 episodes, 50 side by side, test seed 10,000 + seed):
- the run's test: `clean` in cc and cn; in a team game `vs-untrained`, the run's team against the
  untrained networks of the same seed on the other side;
- the `untrained` reference's clean test of the same seed (`untrained@h<h>` for a history run: networks
  of its own input size).

Both tests reset the same envs from the same seed, so episode e starts from the same state in both (the
probe checks it on every first observation), and the difference is paired by episode: its mean and a
normal 95 % half-width over the 400 episodes. Each replayed mean must equal the store's row.

On pp (simple_tag) the prey's episode reward splits in two: each step it loses 10 per predator touching
it, and MPE's boundary penalty for leaving the arena. Every predator gains 10 per touching pair, so
collisions = the predators' team reward / 10 and boundary = −(prey + predators); the probe reports both.

    python docs/records/2026-12-24/learning_findings/probe.py --out docs/records/2026-12-24/learning_findings/probe.json

``--findings scenario/method/team,...`` probes other runs the same way (the ablations' findings).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from torchrl_mgspa.bench.core_report import untrained_reference
from torchrl_mgspa.bench.grid import Job
from torchrl_mgspa.bench.runner import eval_arguments
from torchrl_mgspa.evaluation.protocol import team_returns
from torchrl_mgspa.training.checkpoint import atomic_write_text

sys.path.insert(0, str(Path(__file__).resolve().parents[4] / "benchmarks"))
import _store_probe  # noqa: E402  (benchmarks/_store_probe.py: a test replayed with its episodes kept, the record)

#: The findings of docs/results.md at the store of this record: (scenario, method, team).
FINDINGS = (
    ("cc", "rmaac-linear", "agent"),
    ("ka", "rmaac-gaussian", "adversary"),
    ("pp", "rmaac-gaussian", "adversary"),
    ("pp", "maddpg", "adversary"),
    ("pp", "rmaac-gaussian", "agent"),
    ("pp", "maddpg", "agent"),
    ("pp", "m3ddpg", "agent"),
    ("pp", "rmaac-linear", "adversary"),
    ("pp", "rmaac-linear", "agent"),
)
TEAM_GAMES = ("pd", "ka", "pp")


def _replay(store: Path, job_id: str, **extra) -> tuple[dict, dict[str, torch.Tensor], dict]:
    """The job's test replayed: (its record, per-team episode rewards, first observations)."""
    rec = json.loads((store / "jobs" / f"{job_id}.json").read_text())
    job = Job.from_dict(rec["job"])
    run_dir, kwargs = eval_arguments(job, store)
    if extra:
        extra = {**extra, "opponents_from": store / job.opponents_from}
    res, rollouts = _store_probe.recorded_evaluate(run_dir, **kwargs, **extra)
    groups = list(res["teams"])
    per_ep = {g: torch.stack([team_returns(r, [g])[g].squeeze() for r in rollouts]).double() for g in groups}
    first = {g: torch.stack([r.get((g, "true_observation"))[0] for r in rollouts]) for g in groups}
    return rec, {"teams": res["teams"], "per_episode": per_ep}, first


def _paired(x: torch.Tensor, y: torch.Tensor) -> tuple[float, float]:
    d = x - y
    return float(d.mean()), 1.96 * float(d.std(unbiased=True)) / math.sqrt(d.numel())


_REFS: dict[str, tuple] = {}  # one replay of each untrained reference, shared by the findings of its scenario


def probe(store: Path, scen: str, method: str, team: str, seed: int) -> dict:
    ref_id = f"ref__{scen}__{untrained_reference(method)}__s{seed}"  # the results page's own pairing
    if ref_id not in _REFS:
        _REFS[ref_id] = _replay(store, ref_id)
    ref_rec, ref, ref_first = _REFS[ref_id]
    if scen in TEAM_GAMES:
        run_rec, run, run_first = _replay(store, f"eval__{scen}__{method}__s{seed}__vs-untrained", team=team)
    else:
        run_rec, run, run_first = _replay(store, f"eval__{scen}__{method}__s{seed}__clean")
    store_row = run_rec["result"]["teams"][team]["mean_reward"]
    same_start = all(torch.equal(ref_first[g], run_first[g]) for g in ref_first)
    row = {"scenario": scen, "method": method, "team": team, "seed": seed, "same_start": same_start,
           "episodes": int(run["per_episode"][team].numel()),
           "run": float(run["per_episode"][team].mean()), "store_row": float(store_row),
           "untrained": float(ref["per_episode"][team].mean()),
           "untrained_store_row": float(ref_rec["result"]["teams"][team]["mean_reward"])}
    row["diff"], row["half_width"] = _paired(run["per_episode"][team], ref["per_episode"][team])
    if scen == "pp":
        parts = {"run": _prey_parts(run), "untrained": _prey_parts(ref)}
        for name, p in parts.items():
            for part, v in p.items():
                row[f"{name}_{part}"] = float(v.mean())
        if team == "agent":
            for part in ("collisions", "boundary"):
                row[f"{part}_diff"], row[f"{part}_half_width"] = _paired(parts["run"][part], parts["untrained"][part])
    return row


def _prey_parts(test: dict) -> dict[str, torch.Tensor]:
    """simple_tag's prey reward per episode split in two: touches (every predator gains 10 per touching
    pair, so the predators' team reward / 10) and the boundary penalty (what is left: −(prey + predators))."""
    prey, pred = test["per_episode"]["agent"], test["per_episode"]["adversary"]
    return {"collisions": pred / 10, "boundary": -(prey + pred)}


def _findings(text: str) -> tuple[tuple[str, str, str], ...]:
    """``--findings``: comma-separated ``scenario/method/team``, e.g. ``pp/maddpg-noise/agent``."""
    out = []
    for item in text.split(","):
        parts = tuple(item.strip().split("/"))
        if len(parts) != 3 or not all(parts):
            raise argparse.ArgumentTypeError(f"{item!r} is not scenario/method/team (e.g. pp/maddpg-noise/agent)")
        out.append(parts)
    return tuple(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", default="benchmarks/results/core")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--findings", type=_findings, default=FINDINGS,
                   help="scenario/method/team,... (default: the nine findings of this record)")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    store, out = Path(a.store), Path(a.out)
    rows: list[dict] = []
    record = _store_probe.new_record(rows)
    for scen, method, team in a.findings:
        for seed in range(a.seeds):
            r = probe(store, scen, method, team, seed)
            rows.append(r)
            extra = ""
            if "collisions_diff" in r:
                extra = (f"; collisions {r['run_collisions']:.2f} vs {r['untrained_collisions']:.2f}, "
                         f"boundary {r['run_boundary']:.2f} vs {r['untrained_boundary']:.2f}")
            print(f"{scen} {method} {team} s{seed}: {r['run']:.2f} (store {r['store_row']:.2f}) − untrained "
                  f"{r['untrained']:.2f} = {r['diff']:.2f} ± {r['half_width']:.2f}, same start {r['same_start']}{extra}",
                  flush=True)
            atomic_write_text(out, json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
