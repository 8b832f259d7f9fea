"""``mgspa eval``: test a trained run under the paper's attacks (mean and variance per team)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["register"]

# Kept in sync with torchrl_mgspa.evaluation.ATTACK_CHOICES (a test checks); listed here so that
# `mgspa --help` does not import torch.
ATTACKS = ("none", "random", "trained", "trained-gaussian", "uniform", "fixed-gaussian", "laplace", "non-optimal",
           "best-response", "critic", "mad")


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(
        name, help="evaluate a trained run under an attack",
        description="Deterministic agents, N test episodes, mean and variance of the episode reward per team.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR",
                   help="a run written by `mgspa train`, or a weights directory of the benchmark store "
                        "(config.json + weights.pt, read with torch.load(weights_only=True))")
    p.add_argument("--attack", choices=ATTACKS, default="none", help="the test condition (docs/training.md, `mgspa eval`)")
    p.add_argument("--epsilon", type=float, default=None, help="ε of the attack (default: the run's)")
    p.add_argument("--sigma", type=float, default=None, help="σ of fixed-gaussian (default 1)")
    p.add_argument("--episodes", type=int, default=400, help="test episodes (the paper: 400)")
    p.add_argument("--num-envs", type=int, default=1,
                   help="test episodes played side by side (many times faster; the benchmark store uses 50): "
                        "results depend on it, so compare runs tested with the same value")
    p.add_argument("--seed", type=int, default=0, help="seeds the test envs and the attack's noise")
    p.add_argument("--adversary-from", metavar="RUN_DIR", default=None,
                   help="use the state adversaries of another run (same scenario)")
    p.add_argument("--opponents-from", metavar="RUN_DIR", default=None,
                   help="every group but --team acts with this run's actors (same scenario), e.g. the untrained "
                        "networks of the benchmark store: one team tested against other opponents")
    p.add_argument("--team", metavar="GROUP", default=None,
                   help="with --opponents-from: the group that keeps RUN_DIR's actors (e.g. agent or adversary)")
    p.add_argument("--log", metavar="FILE.mcap", default=None,
                   help="MCAP file for the test episodes (default RUN_DIR/eval/ATTACK-sSEED[-N].mcap)")
    p.add_argument("--trajectories", action="store_true", help="log per-step true and perceived positions")
    w = p.add_argument_group("worst-case attacks (best-response, critic, mad), all within the run's ε-set")
    w.add_argument("--attack-steps", type=int, default=None, help="PGD steps of critic/mad (default 10)")
    w.add_argument("--attack-step-size", type=float, default=None,
                   help="PGD step of critic/mad as a fraction of ε (default 0.25)")
    w.add_argument("--br-episodes", type=int, default=None,
                   help="training budget of the fresh best-response state adversary (default 2000)")
    w.add_argument("--br-episodes-per-round", type=int, default=None, help="episodes per best-response round (default 10)")
    w.add_argument("--br-updates-per-round", type=int, default=None, help="gradient updates per round (default 25)")
    w.add_argument("--br-batch-size", type=int, default=None, help="best-response replay minibatch (default 1024)")
    w.add_argument("--br-tol", type=float, default=None,
                   help="plateau rule: stop when the moving-average improvement is below this fraction (default 0.02)")
    w.add_argument("--br-window", type=int, default=None, help="plateau rule: rounds per moving average (default 5)")
    p.add_argument("--json", action="store_true", help="print the result as one line of JSON (no progress bar)")
    p.add_argument("--progress", action="store_true",
                   help="show the progress bar even when stderr is not a terminal (it is shown on a terminal)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads; the 2x64 networks gain nothing from more, and on a busy "
                        "2-core machine 2 threads made collection 8x slower")
    p.set_defaults(func=_run)


_GRADIENT_FLAGS = {"attack_steps": "steps", "attack_step_size": "step_size"}
_BR_FLAGS = {"br_episodes": "max_episodes", "br_episodes_per_round": "episodes_per_round",
             "br_updates_per_round": "updates_per_round", "br_batch_size": "batch_size", "br_tol": "tol",
             "br_window": "window"}


def attack_options_from_args(args: argparse.Namespace) -> dict | None:
    """The ``attack_options`` of :func:`~torchrl_mgspa.evaluation.evaluate` from the flags given."""
    grad = {o: getattr(args, f) for f, o in _GRADIENT_FLAGS.items() if getattr(args, f, None) is not None}
    br = {o: getattr(args, f) for f, o in _BR_FLAGS.items() if getattr(args, f, None) is not None}
    if grad and args.attack not in ("critic", "mad"):
        raise ValueError(f"--attack-steps/--attack-step-size apply to --attack critic or mad, not {args.attack!r}")
    if br and args.attack != "best-response":
        raise ValueError(f"--br-* options apply to --attack best-response, not {args.attack!r}")
    return (grad or br) or None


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
    if args.threads < 1:
        raise ValueError(f"--threads must be an integer >= 1; got {args.threads}")
    if args.num_envs < 1:
        raise ValueError(f"--num-envs must be an integer >= 1; got {args.num_envs}")
    if (args.opponents_from is None) != (args.team is None):
        raise ValueError("--opponents-from and --team go together (--team: the group that keeps RUN_DIR's actors)")
    if args.opponents_from is not None and not (Path(args.opponents_from) / "config.json").is_file():
        raise ValueError(f"--opponents-from {args.opponents_from} is not a training run (no config.json)")
    from torchrl_mgspa.cli.paths import check_dir, check_file

    if args.log:
        check_file("--log", args.log, overwrite=False)  # the MCAP logger creates missing directories
    else:  # the default log goes under RUN_DIR/eval/
        check_dir("--log", run_dir / "eval", hint="the default log is under RUN_DIR; give --log FILE.mcap elsewhere")
    import torch

    from torchrl_mgspa.evaluation import evaluate

    torch.set_num_threads(args.threads)

    options = attack_options_from_args(args)
    log = Path(args.log) if args.log else _default_log(run_dir, args.attack, args.seed)
    res = evaluate(run_dir, attack=args.attack, epsilon=args.epsilon, sigma=args.sigma, episodes=args.episodes,
                   seed=args.seed, adversary_from=args.adversary_from, log_path=log, trajectories=args.trajectories,
                   attack_options=options, num_envs=args.num_envs, opponents_from=args.opponents_from, team=args.team,
                   progress=not (args.json or args.no_progress) and (args.progress or sys.stderr.isatty()))
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{res['algo']} on {res['scenario']}, attack {res['attack']}, {res['episodes']} episodes, seed {res['seed']}")
    for g, t in res["teams"].items():
        print(f"  team {g}: mean episode reward {t['mean_reward']:.3f}, variance {t['var_reward']:.3f}")
    if "best_response" in res:
        br = res["best_response"]
        print(f"best-response state adversary: {br['episodes']} training episodes, {br['rounds']} rounds, "
              f"stopped by {br['stopped']}")
    print(f"MCAP log: {res['log']}")
    return 0
