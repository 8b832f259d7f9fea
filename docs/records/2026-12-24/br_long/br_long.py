"""Does pp's best-response attack reach a plateau past 8,000 episodes, and what is it doing?

One long best-response training against a store run's frozen agents, tested at several budgets on the
way. With the plateau rule off, the options fix the schedule, so the adversaries after B episodes are
those of a fresh run with budget B: each checkpoint is tested exactly as the grid tests a best response
(400 episodes, 50 side by side, test seed 10,000 + the run's seed), and the 4,000-episode checkpoint
must equal the store's best-response row. The test runs inside the training's `on_round` callback with
the RNG states saved and restored, so it does not change the training that follows. Its rows have the
keys of `benchmarks/br_budget.py`'s, so the record can go into the store's `br_budget/`.

For pp's prey it also splits the attacked prey's episode reward into simple_tag's boundary penalty (from
the prey's true position) and the rest, and measures how often the prey is outside the [-1, 1] box.

    python docs/records/2026-12-24/br_long/br_long.py benchmarks/results/core/weights/pp/m3ddpg-s0 \\
        --budgets 1000 2000 4000 8000 12000 16000 20000 24000 --out br_long.json
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_mgspa.evaluation.attacks import BestResponseOptions, train_best_response
from torchrl_mgspa.evaluation import load_run, play_episodes, team_returns
from torchrl_mgspa.training.build import build_env

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "2026-12-23" / "pp_prey"))
from pp_prey import boundary_penalty  # noqa: E402  (simple_tag's `bound`, one definition)


def test(run, cfg, advs, seed: int, episodes: int) -> dict:
    """The grid's best-response test of `advs` (evaluate()'s episodes), plus the prey's position statistics."""
    env = build_env(cfg.replace(perturbation="linear"), psets={g: a.pset for g, a in advs.items()},
                    adversaries=advs, attack="adversary", seed=seed)
    groups = list(run.parts.specs)
    rollouts = list(play_episodes(env, run.parts.policy, episodes, max_steps=cfg.max_steps))
    env.close()
    returns = [team_returns(r, groups) for r in rollouts]
    out = {"teams": {g: float(np.mean([float(r[g]) for r in returns])) for g in groups}}
    if cfg.scenario == "pp":
        batch = torch.stack(rollouts)
        pos = batch.get(("agent", "true_observation"))[..., 0, 2:4]  # the prey's true position (E, T, 2)
        reward = batch.get(("next", "agent", "reward"))[..., 0, 0].sum(-1)
        pen = boundary_penalty(pos).sum(-1)
        out["prey"] = {"boundary_penalty": -float(pen.mean()), "rest": float((reward + pen).mean()),
                       "share_of_steps_outside_box": float((pos.abs().amax(-1) > 1).float().mean()),
                       "mean_distance_from_centre": float(pos.norm(dim=-1).mean())}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="weights directory of a store run")
    p.add_argument("--budgets", type=int, nargs="+", required=True, help="episodes at which to test")
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--out", required=True, help="JSON file, rewritten after each checkpoint")
    args = p.parse_args(argv)
    if any(b < 10 or b % 10 for b in args.budgets):
        print("--budgets must be multiples of 10 (the episodes per round), >= 10", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    run = load_run(args.run)
    cfg = run.config.replace(num_envs=50)
    seed = 10_000 + run.config.seed
    budgets = sorted(set(args.budgets))
    out = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "command": " ".join(sys.argv),
           "run": args.run, "test_seed": seed, "rows": []}
    t0 = time.monotonic()

    def on_round(advs, episodes):
        if episodes not in budgets:
            return
        states = torch.get_rng_state(), np.random.get_state(), random.getstate()
        try:
            # The keys of benchmarks/br_budget.py's rows, so the store's br_budget/ can hold this record.
            row = {"run": args.run, "budget": episodes, "rule": "fixed", "br_episodes": episodes,
                   "stopped": "budget", **test(run, cfg, advs, seed, args.episodes),
                   "wall_s_since_start": round(time.monotonic() - t0, 1)}
        finally:
            torch.set_rng_state(states[0])
            np.random.set_state(states[1])
            random.setstate(states[2])
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")

    torch.manual_seed(seed)  # as evaluate() does before it builds the attack
    _, info = train_best_response(run, cfg, options=BestResponseOptions(max_episodes=budgets[-1], min_rounds=10**9),
                                  seed=seed, on_round=on_round)
    out["group_returns"] = info["group_returns"]  # the attack's training curve, one value per round
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
