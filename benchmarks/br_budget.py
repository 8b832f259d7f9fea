"""Does the best-response attack reach a plateau? Its attacked reward against the training budget.

For each weights directory of the benchmark store, trains a fresh best-response state adversary with
a FIXED budget (the plateau rule switched off) for each budget given, and tests the frozen policy
under it exactly as the grid does (400 episodes, 50 side by side, test seed 10,000 + the run's seed).
Also runs the default rule (stops on a plateau, at most 2,000 episodes) for comparison.

    python benchmarks/br_budget.py benchmarks/results/core/weights/cc/rmaac-linear-s0 \\
        benchmarks/results/core/weights/cc/maddpg-s0 --budgets 100 300 1000 3000 --out br_budget.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="weights directories (or run directories)")
    p.add_argument("--budgets", type=int, nargs="+", default=[100, 300, 1000, 3000])
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--num-envs", type=int, default=50)
    p.add_argument("--out", required=True, help="JSON file")
    p.add_argument("--no-default-rule", action="store_true", help="only the fixed budgets, not the plateau rule")
    args = p.parse_args(argv)
    if any(b < 1 for b in args.budgets):
        print("--budgets must be integers >= 1", file=sys.stderr)
        return 2
    import torch

    from torchrl_mgspa.evaluation import evaluate
    from torchrl_mgspa.training import TrainConfig

    torch.set_num_threads(1)
    out = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "command": " ".join(sys.argv),
           "rows": []}
    for run in args.runs:
        seed = TrainConfig.from_json(Path(run) / "config.json").seed
        for budget in ([] if args.no_default_rule else [None]) + list(args.budgets):
            opts = {} if budget is None else {"max_episodes": budget, "min_rounds": 10**9}
            t0 = time.monotonic()
            res = evaluate(run, attack="best-response", episodes=args.episodes, seed=10_000 + seed,
                           num_envs=args.num_envs, attack_options=opts or None)
            br = res["best_response"]
            row = {"run": run, "budget": budget, "rule": "plateau rule (default)" if budget is None else "fixed",
                   "br_episodes": br["episodes"], "stopped": br["stopped"],
                   "teams": {g: t["mean_reward"] for g, t in res["teams"].items()},
                   "wall_s": round(time.monotonic() - t0, 1)}
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
            Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
