"""Do pp's predators learn during training? Each team's training reward, first 5 points against last 5.

Reads the store's training records only (`jobs/train__pp__<method>__s<seed>.json`, one point per 100
training episodes; RMAAC's points are under its own state adversaries). Prints per method the mean over
seeds and the Student-t 95 % half-width of (last 5 points' mean − first 5 points' mean), per team.

    python docs/records/2026-12-24/pp_predators/curve.py [--store benchmarks/results/core]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchrl_mgspa.bench.core_report import _fmt, interval


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", default="benchmarks/results/core")
    a = p.parse_args()
    print("| method | team | seeds | first 5 points | last 5 points | last − first |\n|---|---|---|---|---|---|")
    for m in ("rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg"):
        curves = [json.loads(f.read_text())["result"]["curve"]["team_reward"]
                  for f in sorted(Path(a.store, "jobs").glob(f"train__pp__{m}__s*.json"))]
        for team in ("adversary", "agent"):
            first = [sum(c[team][:5]) / 5 for c in curves]
            last = [sum(c[team][-5:]) / 5 for c in curves]
            mean, half = interval([y - x for x, y in zip(first, last)])
            n = len(curves)
            print(f"| {m} | {team} | {n} | {sum(first) / n:.2f} | {sum(last) / n:.2f} | {_fmt(mean, half)} |")


if __name__ == "__main__":
    main()
