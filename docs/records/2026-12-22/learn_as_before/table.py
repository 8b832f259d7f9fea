"""The README's comparison from the JSON records here: per workload and algorithm, each side's final
mean episode reward per seed, its mean and standard deviation over seeds, and Welch's t of NEW − OLD.

    python docs/records/2026-12-22/learn_as_before/table.py
"""

from __future__ import annotations

import json
import math
import statistics
from collections import defaultdict
from pathlib import Path

here = Path(__file__).parent
runs: dict[tuple[str, str], dict[str, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
for p in sorted(here.glob("W*_*_s*_*.json")):
    workload, algo, seed, side = p.stem.split("_")
    runs[(workload, algo)][side][int(seed[1:])] = json.loads(p.read_text())["final_mean_episode_reward"]


def summary(vals: list[float]) -> str:
    if len(vals) < 2:
        return f"{vals[0]:.2f} (n=1)"
    return f"{statistics.mean(vals):.2f} ± {statistics.stdev(vals):.2f} sd (n={len(vals)})"


print("| run | side | per seed | mean ± sd | Welch t (NEW − this side) |")
print("|---|---|---|---|---|")
for (workload, algo), sides in sorted(runs.items()):
    new = list(sides.get("new", {}).values())
    for side in ("old", "oldfixed", "new", "newdefault"):
        if side not in sides:
            continue
        vals = [sides[side][s] for s in sorted(sides[side])]
        t = "–"
        if side not in ("new", "newdefault") and len(vals) > 1 and len(new) > 1:
            se = math.sqrt(statistics.variance(new) / len(new) + statistics.variance(vals) / len(vals))
            t = f"{(statistics.mean(new) - statistics.mean(vals)) / se:.2f}"
        seeds = " / ".join(f"s{s} {sides[side][s]:.2f}" for s in sorted(sides[side]))
        print(f"| {workload} {algo} | {side} | {seeds} | {summary(vals)} | {t} |")
