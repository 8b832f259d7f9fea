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
FORMULATIONS = ("regret", "worst_state", "weighted", "per_state")
STEP_SIZES = ("rescaled", "polynomial", "constant")
EXPLORATIONS = ("balanced", "uniform")
MAX_STEPS = 1_000_000  # already about an hour of CPU: anything larger is a typo
#: our defaults (the RE-returning setting) and the paper's (``--paper``)
DEFAULTS = {"steps": 200_000, "step_size": "rescaled", "lr": 0.1, "exploration": "balanced", "explore": 1.0,
            "target_exploitability": 0.1}
PAPER = {"steps": 7500, "step_size": "constant", "lr": 0.1, "exploration": "uniform", "explore": 1.0,
         "target_exploitability": None}


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="tabular robust multi-agent Q-learning (RMAQ) on the paper's two-player game",
        description="Run RMAQ (paper eq. def_qlearning) with an exact stage-game solver in which each "
        "agent's policy sees only its perturbed state, until the learned policies are a robust equilibrium "
        "up to --target-exploitability (every player's best-response gain, stochastic memoryless agent "
        "deviations included, certified). --paper runs the paper's setting instead (lr 0.1 constant, "
        "uniform exploration, 7500 steps, no stopping rule).",
    )
    # numbers are parsed here, not by argparse, so that a bad value is refused in one line naming the
    # flag and its range (argparse would print the whole usage block)
    p.add_argument("--game", default="two-player", help=f"one of {', '.join(GAMES)} (default two-player)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's setting: --step-size constant --lr 0.1 --exploration uniform --steps 7500, no stopping rule")
    p.add_argument("--steps", default=None,
                   help=f"step budget, integer in [1, {MAX_STEPS}] (default {DEFAULTS['steps']}; {PAPER['steps']} with --paper)")
    p.add_argument("--target-exploitability", default=None,
                   help="stop at the first check where every player's best-response gain is <= this (number >= 0, "
                   f"or 'none' to run the whole budget; default {DEFAULTS['target_exploitability']}; none with --paper)")
    p.add_argument("--check-every", default="1000", help="steps between stopping-rule checks, integer in [1, 1000000] (default 1000)")
    p.add_argument("--step-size", default=None, help="rescaled (default: 1/(1+(1-gamma)(n-1))), polynomial (1/n^omega) or constant (--lr)")
    p.add_argument("--lr", default=None, help="step size of --step-size constant, in (0, 1] (default 0.1)")
    p.add_argument("--omega", default="1.0", help="exponent of rescaled (0, 1] / polynomial (0.5, 1] (default 1)")
    p.add_argument("--exploration", default=None, help="balanced (default: least-visited (a, b)) or uniform (random (a, b))")
    p.add_argument("--explore", default=None, help="probability of an exploratory (a, b) per step, in [0, 1] (default 1)")
    p.add_argument("--gamma", default="0.99", help="discount factor in [0, 1) (default 0.99)")
    p.add_argument("--epsilon", default="1.0", help="perturbation radius, number in [0, 1e6]; < 1 leaves the state adversaries only b = 0 (default 1)")
    p.add_argument("--episode-length", default="25", help="steps per episode, integer in [1, 1000000] (default 25)")
    p.add_argument("--formulation", default="regret",
                   help=f"how the stage game combines the true states: {', '.join(FORMULATIONS)} (default regret; docs/rmaq.md); "
                   "per_state lets policies see the true state")
    p.add_argument("--seed", default="0", help="integer in [0, 4294967295] (default 0)")
    p.add_argument("--out", default=None, help="directory for the MCAP log (DIR/log.mcap)")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    def _one_line_error(message: str) -> None:
        # what argparse itself still refuses (a flag without its value, an unknown flag): one line, exit 2
        import sys

        print(f"mgspa rmaq: error: {message}", file=sys.stderr)
        sys.exit(2)

    p.error = _one_line_error
    p.set_defaults(func=_run)


def _int(flag: str, text, lo: int, hi: int) -> int:
    from torchrl_mgspa.cli import CLIError

    try:
        value = int(str(text).strip())
    except ValueError:
        value = None
    if value is None or not (lo <= value <= hi):
        raise CLIError(f"{flag} must be an integer in [{lo}, {hi}], got {text!r}")
    return value


def _float(flag: str, text, allowed: str, ok) -> float:
    from torchrl_mgspa.cli import CLIError

    try:
        value = float(str(text).strip())
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or not ok(value):
        raise CLIError(f"{flag} must be a number in {allowed}, got {text!r}")
    return value


def _choice(flag: str, text, choices: tuple) -> str:
    from torchrl_mgspa.cli import CLIError

    if text not in choices:
        raise CLIError(f"{flag} must be one of {', '.join(choices)}, got {text!r}")
    return text


def _validate(args) -> dict:
    """Every option, converted and range-checked: ``{name: value}`` (raises CLIError in one line)."""
    from torchrl_mgspa.cli import CLIError

    if args.paper:
        fixed = [f for f, v in (("--steps", args.steps), ("--step-size", args.step_size), ("--lr", args.lr),
                                ("--exploration", args.exploration), ("--explore", args.explore),
                                ("--target-exploitability", args.target_exploitability)) if v is not None]
        if fixed:
            raise CLIError(f"--paper fixes {', '.join(fixed)}; drop {'it' if len(fixed) == 1 else 'them'} or drop --paper")
    base = PAPER if args.paper else DEFAULTS

    def pick(name):
        v = getattr(args, name)
        return base[name] if v is None else v

    cfg = {
        "game": _choice("--game", args.game, GAMES),
        "formulation": _choice("--formulation", args.formulation, FORMULATIONS),
        "step_size": _choice("--step-size", pick("step_size"), STEP_SIZES),
        "exploration": _choice("--exploration", pick("exploration"), EXPLORATIONS),
        "steps": _int("--steps", pick("steps"), 1, MAX_STEPS),
        "check_every": _int("--check-every", args.check_every, 1, MAX_STEPS),
        "episode_length": _int("--episode-length", args.episode_length, 1, MAX_STEPS),
        "seed": _int("--seed", args.seed, 0, 2**32 - 1),
        "gamma": _float("--gamma", args.gamma, "[0, 1)", lambda x: 0.0 <= x < 1.0),
        "lr": _float("--lr", pick("lr"), "(0, 1]", lambda x: 0.0 < x <= 1.0),
        "explore": _float("--explore", pick("explore"), "[0, 1]", lambda x: 0.0 <= x <= 1.0),
        "epsilon": _float("--epsilon", args.epsilon, "[0, 1e6]", lambda x: 0.0 <= x <= 1e6),
    }
    if cfg["step_size"] == "polynomial":
        cfg["omega"] = _float("--omega", args.omega, "(0.5, 1] for --step-size polynomial", lambda x: 0.5 < x <= 1.0)
    else:
        cfg["omega"] = _float("--omega", args.omega, "(0, 1]", lambda x: 0.0 < x <= 1.0)
    target = pick("target_exploitability")
    if target is None or str(target).strip().lower() == "none":
        cfg["target_exploitability"] = None
    else:
        cfg["target_exploitability"] = _float("--target-exploitability", target, "[0, 1e9] or 'none'",
                                              lambda x: 0.0 <= x <= 1e9)
    if cfg["target_exploitability"] is not None and cfg["formulation"] == "per_state":
        raise CLIError("--target-exploitability needs an MG-SPA policy: --formulation per_state has none; add --target-exploitability none")
    if args.paper and cfg["formulation"] == "per_state":
        pass  # the paper's setting runs any formulation (no stopping rule)
    cfg["settings"] = "paper" if args.paper else "default"
    return cfg


def _run(args) -> int:
    cfg = _validate(args)
    if args.out is not None:
        from torchrl_mgspa.cli.paths import check_dir

        check_dir("--out", args.out)
    import numpy as np

    from torchrl_mgspa.envs.tabular import two_player_game
    from torchrl_mgspa.rmaq import RMAQ, robust_value_iteration

    game = two_player_game(gamma=cfg["gamma"], epsilon=cfg["epsilon"])
    v_star, _, _ = robust_value_iteration(game, formulation=cfg["formulation"], tol=1e-9)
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
        logger.log_config(cfg)

        def log_fn(record: dict) -> None:
            logger.log_record("/rmaq/episode", record, flush=True)

    try:
        learner = RMAQ(
            game,
            lr=cfg["lr"],
            episode_length=cfg["episode_length"],
            explore=cfg["explore"],
            formulation=cfg["formulation"],
            seed=cfg["seed"],
            reference_value=v_star,
            log_fn=log_fn,
            step_size=cfg["step_size"],
            omega=cfg["omega"],
            exploration=cfg["exploration"],
        )
        res = learner.run(cfg["steps"], target_exploitability=cfg["target_exploitability"], check_every=cfg["check_every"])
    finally:
        if logger is not None:
            logger.finish()
    out = res.to_dict(game)
    out["settings"] = cfg["settings"]  # "paper": the paper's lr 0.1 / 7500 steps; "default": ours
    out["steps_budget"] = cfg["steps"]
    for k in ("game", "gamma", "epsilon", "seed", "formulation"):
        out[k] = cfg[k]
    out["lr"] = cfg["lr"] if cfg["step_size"] == "constant" else None
    if args.json:
        print(json.dumps(out))
        return 0
    names = game.state_names
    sched = res.schedule
    label = "the paper's setting" if cfg["settings"] == "paper" else "default setting"
    print(f"{label}: step size {sched['alpha']}, {sched['exploration']} exploration, budget {cfg['steps']} steps, "
          + ("no stopping rule" if cfg["target_exploitability"] is None else
             f"stop when every best-response gain <= {cfg['target_exploitability']:g} (checked every {cfg['check_every']} steps)"))
    print(f"RMAQ on the {cfg['game']} game: {res.steps} steps, formulation {res.stage.formulation}, "
          f"{res.wall_seconds:.2f} s wall, {res.cpu_seconds:.2f} s CPU ({res.stage_solves} stage solves, {res.lp_calls} HiGHS LPs, max duality gap {res.max_stage_gap:.1e})")
    print(f"reference ṽ* (robust value iteration): {np.round(v_star[0], 4).tolist()}")
    for i in range(game.num_agents):
        pv = ", ".join(f"{names[s]} {res.policy_value[i, s]:.4f}" for s in range(game.num_states))
        qv = ", ".join(f"{names[s]} {res.q_value[i, s]:.4f}" for s in range(game.num_states))
        print(f"agent {i}: exact value of the learned policy: {pv} | Q-derived value: {qv}")
    within = "not reached" if res.steps_to_within is None else f"step {res.steps_to_within}"
    print(f"Q-derived values within {100 * res.within_tol:.0f}% of ṽ* since: {within}")
    if out["exploitability"]:
        print("best-response gain per player (max over states; agents: certified upper bound over stochastic "
              f"memoryless deviations, tol {out['exploitability_tol']:.1e}; adversaries: exact): "
              + ", ".join(f"{k} {v:.4f}" for k, v in out["exploitability"].items()))
    if cfg["target_exploitability"] is not None:
        print(f"target exploitability {cfg['target_exploitability']:g}: "
              + (f"reached at step {res.steps}" if res.target_reached else f"NOT reached within {res.steps} steps"))
    for k, pol in out["policies"].items():
        print(f"{k}: " + "; ".join(f"{o}: {np.round(p, 3).tolist()}" for o, p in pol.items()))
    if res.stage.product_loss > 1e-9:
        print(f"note: no optimal product team strategy was found; the reported one gives up {res.stage.product_loss:.3g} "
              "of guaranteed stage value (see the gains above)")
    if not res.stage.adversary_product:
        print("note: the state adversaries' stage strategy is correlated; the policies above are its marginals")
    return 0
