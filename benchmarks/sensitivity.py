"""How much do the trained actions depend on the observation, and how far can an attack move them?

RM2's policies hold up best under the worst-case attack in cc, cn and pp, while their clean reward is
below MADDPG's (docs/results.md). A policy whose action hardly depends on its observation cannot be
moved by a state perturbation either, so robustness can come from ignoring the state. This probe
measures that on the store's weights.

For each trained run of the store (the four core methods, RM1-qsa and MA-noise; Markov policies only, as the
MAD attack needs), it replays the grid's clean test (400 episodes, 50 side by side, test seed 10,000 +
seed, the arguments of the store's `clean` record; its team rewards must equal the store's row) and,
on every true observation s of those episodes, per group (means over agents, steps and action
coordinates; actions are tanh-squashed into [-1, 1]):
- `mean_abs_action`: |π(s)|;
- `spread`: the standard deviation of π(s) over the visited states (how much the action depends on
  the state at all);
- `random_change`: |π(s + u) − π(s)|, u uniform in the run's ε box;
- `mad_change`: |π(s + b) − π(s)|, b the grid's MAD attack (`GradientAttack(objective="mad")`: 10
  PGD steps of 0.25 ε maximising ‖π(s + b) − π(s)‖², random start), on the states of the clean test
  (the grid's `mad` test attacks the states of its own attacked episodes instead).

    python benchmarks/sensitivity.py --out benchmarks/results/core/sensitivity/DATE.json [--scenarios cn,pp]

docs/results.md reads the records of the store's ``sensitivity/`` folder ("How much do the actions
depend on the observation?"); a later file's row replaces an earlier one of the same run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_mgspa.bench.grid import Job
from torchrl_mgspa.bench.runner import eval_arguments
from torchrl_mgspa.evaluation import load_run
from torchrl_mgspa.evaluation.attacks import GradientAttack
from torchrl_mgspa.training.build import build_psets

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _store_probe  # noqa: E402  (benchmarks/_store_probe.py: the probes' command line and record)

METHODS = ("rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg", "rmaac-linear-qsa", "maddpg-noise")


def _actions(actors, g: str, obs: torch.Tensor) -> torch.Tensor:
    return actors[g](TensorDict({(g, "observation"): obs}, batch_size=obs.shape[:-2])).get((g, "action"))


def probe(store: Path, scen: str, method: str, seed: int) -> dict:
    rec = json.loads((store / "jobs" / f"eval__{scen}__{method}__s{seed}__clean.json").read_text())
    run_dir, kwargs = eval_arguments(Job.from_dict(rec["job"]), store)
    if kwargs["attack"] != "none" or kwargs["epsilon"] is not None or rec["job"].get("opponents_from"):
        raise SystemExit(f"{rec['id']}: not a plain clean test")
    run = load_run(run_dir)
    if run.config.history != 1:
        raise SystemExit(f"{run_dir}: history={run.config.history}; the MAD attack supports Markov policies only")
    clean, rollouts = _store_probe.recorded_evaluate(run_dir, **kwargs)  # its rewards are checked below
    groups = list(run.parts.specs)
    psets = build_psets(run.config, run.parts.specs)
    batch = torch.stack(rollouts)
    s = {g: batch.get((g, "true_observation")).reshape(-1, *batch.get((g, "true_observation")).shape[-2:])
         for g in groups}  # (states, n_agents, obs_dim)
    actors = run.parts.actors
    mad = GradientAttack(psets, actors, objective="mad", seed=kwargs["seed"]).attack(s)
    gen = torch.Generator().manual_seed(kwargs["seed"])
    teams = {}
    with torch.no_grad():
        for g in groups:
            a = _actions(actors, g, s[g])
            u = psets[g].project((torch.rand(s[g].shape, generator=gen) * 2 - 1) * psets[g].max_epsilon)
            teams[g] = {
                "mean_abs_action": float(a.abs().mean()),
                "spread": float(a.std(0).mean()),
                "random_change": float((_actions(actors, g, s[g] + u) - a).abs().mean()),
                "mad_change": float((_actions(actors, g, s[g] + mad[g]) - a).abs().mean()),
                "states": int(s[g].shape[0]),
                "clean_reward": float(clean["teams"][g]["mean_reward"]),
                "store_row": float(rec["result"]["teams"][g]["mean_reward"]),
            }
    return {"scenario": scen, "method": method, "seed": seed, "teams": teams}


def _show(r: dict) -> None:
    for g, t in r["teams"].items():
        print(f"{r['scenario']} {r['method']} s{r['seed']} {g}: |a| {t['mean_abs_action']:.3f} spread {t['spread']:.3f} "
              f"random {t['random_change']:.3f} mad {t['mad_change']:.3f} "
              f"(clean {t['clean_reward']:.4f}, store {t['store_row']:.4f})", flush=True)


def main() -> None:
    _store_probe.run(__doc__.splitlines()[0], METHODS, lambda m: ("clean",), probe, _show)


if __name__ == "__main__":
    main()
