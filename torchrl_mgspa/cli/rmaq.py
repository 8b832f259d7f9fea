"""``mgspa rmaq``: tabular robust multi-agent Q-learning on a finite MG-SPA (the paper's two-player game).

Prints the exact value of the learned joint policy, the Q-derived value, every player's
best-response gain and the learned policies; ``--json`` prints them as one JSON object; ``--out DIR``
writes an MCAP log (topic ``/rmaq/episode``, one record per episode) to ``DIR/log.mcap``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

__all__ = ["register"]

GAMES = ("two-player",)


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="tabular robust multi-agent Q-learning (RMAQ) on the paper's two-player game",
        description="Run RMAQ (paper eq. def_qlearning) with an exact stage-game solver in which each "
        "agent's policy sees only its perturbed state. Defaults are the paper's settings.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--game", choices=GAMES, default="two-player", help="the finite MG-SPA to learn")
    p.add_argument("--steps", type=int, default=7500, help="environment steps (one update and one stage solve each)")
    p.add_argument("--gamma", type=float, default=0.99, help="discount factor")
    p.add_argument("--lr", type=float, default=0.1, help="learning rate α (constant)")
    p.add_argument("--epsilon", type=float, default=1.0, help="perturbation radius; < 1 leaves the state adversaries only b = 0")
    p.add_argument("--episode-length", type=int, default=25, help="steps per episode")
    p.add_argument("--explore", type=float, default=1.0, help="probability of a uniformly random joint (a, b) per step")
    p.add_argument(
        "--formulation",
        choices=("regret", "worst_state", "weighted", "per_state"),
        default="regret",
        help="how the stage game combines the true states (docs/rmaq.md); per_state lets policies see the true state",
    )
    p.add_argument("--seed", type=int, default=0, help="seeds the exploration and the game")
    p.add_argument("--out", default=None, help="directory for the MCAP log (DIR/log.mcap)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run)


def _validate(args) -> None:
    from torchrl_mgspa.cli import CLIError

    if args.steps < 1:
        raise CLIError(f"--steps must be a positive integer, got {args.steps}")
    if not (0.0 <= args.gamma < 1.0):
        raise CLIError(f"--gamma must be in [0, 1), got {args.gamma}")
    if not (0.0 < args.lr <= 1.0):
        raise CLIError(f"--lr must be in (0, 1], got {args.lr}")
    if not math.isfinite(args.epsilon) or args.epsilon < 0:
        raise CLIError(f"--epsilon must be a finite number >= 0, got {args.epsilon}")
    if args.episode_length < 1:
        raise CLIError(f"--episode-length must be a positive integer, got {args.episode_length}")
    if not (0.0 <= args.explore <= 1.0):
        raise CLIError(f"--explore must be in [0, 1], got {args.explore}")


def _run(args) -> int:
    _validate(args)
    import numpy as np

    from torchrl_mgspa.envs.tabular import two_player_game
    from torchrl_mgspa.rmaq import RMAQ, robust_value_iteration

    game = two_player_game(gamma=args.gamma, epsilon=args.epsilon)
    v_star, _, _ = robust_value_iteration(game, formulation=args.formulation, tol=1e-9)
    logger = None
    log_fn = None
    if args.out is not None:
        from torchrl_mgspa.cli import CLIError
        from torchrl_mgspa.loggers import MCAPLogger

        out = Path(args.out)
        if (out / "log.mcap").exists():
            raise CLIError(f"--out {out} already holds log.mcap; choose another directory")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise CLIError(f"--out {out} is not writable: {err.strerror or err}") from None
        logger = MCAPLogger(out.name, out.parent, path=out / "log.mcap")
        logger.log_config({k: v for k, v in vars(args).items() if k != "func"})

        def log_fn(record: dict) -> None:
            logger.log_record("/rmaq/episode", record, flush=True)

    try:
        learner = RMAQ(
            game,
            lr=args.lr,
            episode_length=args.episode_length,
            explore=args.explore,
            formulation=args.formulation,
            seed=args.seed,
            reference_value=v_star,
            log_fn=log_fn,
        )
        res = learner.run(args.steps)
    finally:
        if logger is not None:
            logger.finish()
    out = res.to_dict(game)
    out["game"] = args.game
    out["gamma"] = args.gamma
    out["epsilon"] = args.epsilon
    out["lr"] = args.lr
    out["seed"] = args.seed
    if args.json:
        print(json.dumps(out))
        return 0
    names = game.state_names
    print(f"RMAQ on the {args.game} game: {res.steps} steps, formulation {res.stage.formulation}, "
          f"{res.wall_seconds:.2f} s wall, {res.cpu_seconds:.2f} s CPU ({res.stage_solves} stage solves, {res.lp_calls} HiGHS LPs, max duality gap {res.max_stage_gap:.1e})")
    print(f"reference ṽ* (robust value iteration): {np.round(v_star[0], 4).tolist()}")
    for i in range(game.num_agents):
        pv = ", ".join(f"{names[s]} {res.policy_value[i, s]:.4f}" for s in range(game.num_states))
        qv = ", ".join(f"{names[s]} {res.q_value[i, s]:.4f}" for s in range(game.num_states))
        print(f"agent {i}: exact value of the learned policy: {pv} | Q-derived value: {qv}")
    within = "not reached" if res.steps_to_within is None else f"step {res.steps_to_within}"
    print(f"Q-derived values within {100 * res.within_tol:.0f}% of ṽ* since: {within}")
    print("best-response gain per player (max over states): "
          + ", ".join(f"{k} {v:.4f}" for k, v in out["exploitability"].items()))
    for k, pol in out["policies"].items():
        print(f"{k}: " + "; ".join(f"{o}: {np.round(p, 3).tolist()}" for o, p in pol.items()))
    if res.stage.product_loss > 1e-9:
        print(f"note: no optimal product team strategy was found; the reported one gives up {res.stage.product_loss:.3g} "
              "of guaranteed stage value (see the gains above)")
    if not res.stage.adversary_product:
        print("note: the state adversaries' stage strategy is correlated; the policies above are its marginals")
    return 0
