"""``mgspa eval``: test a trained run under the paper's attacks (mean and variance per team)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register"]

# Kept in sync with torchrl_mgspa.evaluation.ATTACK_CHOICES (a test checks); listed here so that
# `mgspa --help` does not import torch.
ATTACKS = ("none", "random", "trained", "uniform", "fixed-gaussian", "laplace", "non-optimal")


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(
        name, help="evaluate a trained run under an attack",
        description="Deterministic agents, N test episodes, mean and variance of the episode reward per team.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--attack", choices=ATTACKS, default="none")
    p.add_argument("--epsilon", type=float, default=None, help="ε of the attack (default: the run's)")
    p.add_argument("--sigma", type=float, default=None, help="σ of fixed-gaussian (default 1)")
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--adversary-from", metavar="RUN_DIR", default=None,
                   help="use the state adversaries of another run (same scenario)")
    p.add_argument("--log", metavar="FILE.mcap", default=None,
                   help="MCAP file for the test episodes (default RUN_DIR/eval/ATTACK-sSEED[-N].mcap)")
    p.add_argument("--trajectories", action="store_true", help="log per-step true and perceived positions")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run)


def _default_log(run_dir: Path, attack: str, seed: int) -> Path:
    d = run_dir / "eval"
    d.mkdir(exist_ok=True)
    p = d / f"{attack}-s{seed}.mcap"
    k = 1
    while p.exists():
        p = d / f"{attack}-s{seed}-{k}.mcap"
        k += 1
    return p


def _run(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    if not (run_dir / "config.json").is_file():
        raise ValueError(f"RUN_DIR {run_dir} is not a training run (no config.json)")
    from torchrl_mgspa.evaluation import evaluate

    log = Path(args.log) if args.log else _default_log(run_dir, args.attack, args.seed)
    res = evaluate(run_dir, attack=args.attack, epsilon=args.epsilon, sigma=args.sigma, episodes=args.episodes,
                   seed=args.seed, adversary_from=args.adversary_from, log_path=log, trajectories=args.trajectories)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{res['algo']} on {res['scenario']}, attack {res['attack']}, {res['episodes']} episodes, seed {res['seed']}")
    for g, t in res["teams"].items():
        print(f"  team {g}: mean episode reward {t['mean_reward']:.3f}, variance {t['var_reward']:.3f}")
    print(f"MCAP log: {res['log']}")
    return 0
