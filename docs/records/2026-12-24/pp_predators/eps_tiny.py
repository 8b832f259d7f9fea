"""pp's predators when RMAAC's perturbation is (almost) zero: is the gap to MADDPG RMAAC's mechanics or b?

For each given RMAAC run (trained as the core grid trains, but with a tiny ε) this prints, beside the
store's RM1 (ε = 0.5) and MA rows of the same seed:
- each team's training reward, the mean of the first and of the last 500 episodes (the store's curves
  have one point per 100 episodes; these are its first and last 5 points);
- the grid's clean test and its learning check: each team against the untrained networks of the
  same seed (400 episodes, 50 side by side, test seed 10,000 + seed).

    python docs/records/2026-12-24/pp_predators/eps_tiny.py RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchrl_mgspa.evaluation import evaluate, load_run
from torchrl_mgspa.loggers.reader import read_mcap

STORE = Path("benchmarks/results/core")


def _curve_ends(team_rewards: dict[str, list[float]]) -> dict[str, tuple[float, float]]:
    return {g: (sum(v[:500]) / 500, sum(v[-500:]) / 500) for g, v in team_rewards.items()}


def _store_rows() -> dict[tuple, float]:
    """pp's rows of the store, ``(method, seed, condition, team) -> mean reward``."""
    rows = (json.loads(line) for line in (STORE / "results.jsonl").read_text().splitlines())
    return {(r["method"], r["seed"], r["condition"], r["team"]): r["mean_reward"] for r in rows if r["scenario"] == "pp"}


def _store_curve(method: str, seed: int) -> dict[str, tuple[float, float]]:
    c = json.loads((STORE / "jobs" / f"train__pp__{method}__s{seed}.json").read_text())["result"]["curve"]["team_reward"]
    return {g: (sum(v[:5]) / 5, sum(v[-5:]) / 5) for g, v in c.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    a = p.parse_args()
    torch.set_num_threads(1)
    store = _store_rows()
    print("| run | ε | seed | predators' training reward, first → last 500 ep. | prey's | predators vs untrained prey | "
          "prey vs untrained predators | clean: predators, prey |\n|---|---|---|---|---|---|---|---|")
    for run_dir in a.runs:
        run = load_run(run_dir)
        seed, eps = run.config.seed, run.config.epsilon
        eps_rec = read_mcap(run_dir).records("/train/episode")
        ends = _curve_ends({g: [r["team_reward"][g] for r in eps_rec] for g in ("adversary", "agent")})
        untrained = STORE / "weights" / "pp" / f"untrained-s{seed}"
        kw = dict(episodes=400, seed=10_000 + seed, num_envs=50)
        vs = {t: evaluate(run_dir, opponents_from=untrained, team=t, **kw)["teams"][t]["mean_reward"] for t in ("adversary", "agent")}
        clean = evaluate(run_dir, **kw)["teams"]
        rows = [(Path(run_dir).name, f"{eps:g}", ends, vs, {t: clean[t]["mean_reward"] for t in clean})]
        for m, label in (("rmaac-linear", "store RM1"), ("maddpg", "store MA")):
            rows.append((label, "0.5" if m.startswith("rmaac") else "–", _store_curve(m, seed),
                         {t: store[m, seed, "vs-untrained", t] for t in ("adversary", "agent")},
                         {t: store[m, seed, "clean", t] for t in ("adversary", "agent")}))
        for name, e, en, v, c in rows:
            print(f"| {name} | {e} | {seed} | {en['adversary'][0]:.2f} → {en['adversary'][1]:.2f} | "
                  f"{en['agent'][0]:.2f} → {en['agent'][1]:.2f} | {v['adversary']:.2f} | {v['agent']:.2f} | "
                  f"{c['adversary']:.2f}, {c['agent']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
