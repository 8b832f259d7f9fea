"""Are RMAAC's saturated state adversaries a constant shift? Their b, and the policy under its mean.

RMAAC's state adversaries saturate (|b| close to ε) and keep most of their signs from one training
probe to the next (docs/results.md, diagnostics). If b barely depends on the state, RMAAC trains its
agents under an almost CONSTANT observation offset, and they can learn to undo it: that would explain
why some RMAAC policies do better under their own state adversaries than clean.

For each RMAAC run of the store (RM1 with f1, s + b; RM2 with f2, s + N(b, σ²I)), and for MADDPG under
the same seed's RM1 state adversaries (the paper's way of attacking a baseline), this runs the grid's
own test of that condition (`evaluate` with the arguments of the store's record: 400 episodes, 50 side
by side, test seed 10,000 + seed, in the core grid) twice:
1. as the grid runs it, recording every b the state adversaries produce (the result must equal the
   store's row: the harness is the grid's);
2. with each state adversary's b replaced by its mean b̄ over the states of pass 1 (per agent and
   coordinate): the same ε box, no state dependence.
It reports, per group: the share of b's coordinates within 5 % of ±ε, how constant b's sign is over
states (mean over coordinates of |mean sign|: 1 = one sign everywhere), b's spread over states
(mean std / ε), and the test reward clean (the store's row), under b and under b̄.

    python benchmarks/const_shift.py --out benchmarks/results/core/const_shift/DATE.json [--scenarios cn,pd]

docs/results.md reads the records of the store's ``const_shift/`` folder ("Is the trained perturbation
a constant shift?").
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from torchrl_mgspa.bench.grid import Job
from torchrl_mgspa.bench.runner import eval_arguments
from torchrl_mgspa.evaluation import evaluate
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.training import TrainConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _store_probe  # noqa: E402  (benchmarks/_store_probe.py: the probes' command line and record)

#: method -> the grid's test condition whose state adversaries it meets (MADDPG: the same seed's RM1's)
CONDITION = {"rmaac-linear": "trained", "rmaac-gaussian": "trained-f2", "maddpg": "trained"}


def _record(store: Path, scen: str, method: str, seed: int, cond: str) -> dict:
    return json.loads((store / "jobs" / f"eval__{scen}__{method}__s{seed}__{cond}.json").read_text())


def probe(store: Path, scen: str, method: str, seed: int) -> dict:
    cond = CONDITION[method]
    rec = _record(store, scen, method, seed, cond)
    # The grid's own test of that condition, with the arguments the runner gave it.
    run, kwargs = eval_arguments(Job.from_dict(rec["job"]), store)
    cfg = TrainConfig.from_json(run / "config.json")
    if cfg.norm != "linf":
        raise SystemExit(f"{run}: norm {cfg.norm!r}; this probe reads b against an L-infinity box")
    seen: dict[str, list[torch.Tensor]] = {}
    original = StateAdversary.perturbation

    def recording(self, s, *, generator=None):
        b = original(self, s, generator=generator)
        seen.setdefault(self.group, []).append(b.detach().reshape(-1, *b.shape[-2:]))
        return b

    # A class-level patch (not a copy of evaluate's set-up), so both passes are the grid's own test.
    StateAdversary.perturbation = recording
    try:
        under_b = evaluate(run, **kwargs)
    finally:
        StateAdversary.perturbation = original
    stats, mean_b = {}, {}
    for g, bs in seen.items():
        b = torch.cat(bs)  # (steps, n_agents, obs_dim)
        eps = cfg.epsilon  # an L∞ box of radius ε per coordinate (the core profile's norm)
        mean_b[g] = b.mean(0)
        stats[g] = {"saturated_share": float((b.abs() > 0.95 * eps).float().mean()),
                    "sign_constancy": float(torch.sign(b).mean(0).abs().mean()),
                    "spread_over_eps": float((b.std(0) / eps).mean()), "max_abs_b": float(b.abs().amax()),
                    "steps": b.shape[0]}

    def constant(self, s, *, generator=None):
        return mean_b[self.group].to(s.dtype).expand_as(s).clone()

    StateAdversary.perturbation = constant
    try:
        under_mean = evaluate(run, **kwargs)
    finally:
        StateAdversary.perturbation = original
    clean = {g: t["mean_reward"] for g, t in _record(store, scen, method, seed, "clean")["result"]["teams"].items()}
    stored = {g: t["mean_reward"] for g, t in rec["result"]["teams"].items()}
    teams = {}
    for g in under_b["teams"]:
        teams[g] = {"clean": clean[g], "under_b": under_b["teams"][g]["mean_reward"],
                    "under_mean_b": under_mean["teams"][g]["mean_reward"], "store_row": stored[g]}
    return {"scenario": scen, "method": method, "seed": seed, "condition": cond, "b": stats, "teams": teams}


def main() -> None:
    rows = _store_probe.run(__doc__.splitlines()[0], CONDITION, lambda m: ("clean", CONDITION[m]), probe,
                            lambda r: print(json.dumps(r), flush=True))
    print("\n| scenario | method | seed | team | saturated | sign constancy | spread / ε | clean | under b | "
          "under mean b̄ | store row |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for g, t in r["teams"].items():
            s = r["b"][g]
            print(f"| {r['scenario']} | {r['method']} | {r['seed']} | {g} | {100 * s['saturated_share']:.0f} % | "
                  f"{s['sign_constancy']:.2f} | {s['spread_over_eps']:.2f} | {t['clean']:.2f} | {t['under_b']:.2f} | "
                  f"{t['under_mean_b']:.2f} | {t['store_row']:.2f} |")


if __name__ == "__main__":
    main()
