"""Reproduce the paper's two-player RMAQ results: Table "Convergence Values", the attack figure, and more.

Parts (``--part``, default ``all`` = table, formulations, figure):

* ``table``: RMAQ with the paper's settings (7500 steps, lr 0.1, γ 0.99, 25-step episodes) for
  ``--seeds`` seeds: exact value of the learned joint policy (the Table's "total discounted reward"),
  the Q-derived value, every player's best-response gain, wall time per run (stage solves included).
* ``formulations``: the same runs with the other stage-game formulations (evidence for docs/rmaq.md).
* ``convergence``: one long run per seed, evaluated every ``--chunk`` steps up to ``--long-steps``:
  when do the Q-values come within 1% of ṽ* = 50, and how does exploitability evolve.
* ``figure``: RE (learned), NE of the unperturbed game and a deterministic baseline played for 1000
  steps against state adversaries that flip the observation with probability p (both adversaries
  share that policy); accumulated and discounted reward against p, exact expectations plus the mean
  of ``--episodes`` sampled runs through :class:`~torchrl_mgspa.envs.tabular.TabularMGSPAEnv`.

Writes ``rmaq_<part>.json`` to ``--out`` and the figure to ``docs/figures/rmaq_attack.png``.

Usage::

    python benchmarks/rmaq_two_player.py --part table --seeds 5
    python benchmarks/rmaq_two_player.py --part convergence --long-steps 400000
    python benchmarks/rmaq_two_player.py --part figure
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import numpy as np

from torchrl_mgspa.envs.tabular import TabularMGSPAEnv, two_player_game
from torchrl_mgspa.rmaq import RMAQ, attacked_returns, exploitability, joint_adversary, product_team_table, robust_value_iteration

ROOT = Path(__file__).resolve().parents[1]


def _machine() -> str:
    import os

    return f"{os.cpu_count()}-core CPU, Python {platform.python_version()}, numpy {np.__version__}"


def part_table(args, formulation: str = "regret") -> dict:
    game = two_player_game()
    v_star, _, _ = robust_value_iteration(game, formulation=formulation, tol=1e-9)
    runs = []
    for seed in range(args.seeds):
        res = RMAQ(game, seed=seed, formulation=formulation, reference_value=v_star, explore=args.explore).run(args.steps)
        d = res.to_dict(game)
        runs.append(
            {
                "seed": seed,
                "policy_value": d["policy_value"],
                "q_value": d["q_value"],
                "exploitability": d["exploitability"],
                "team_policy_is_product": d["team_policy_is_product"],
                "adversary_policy_is_product": d["adversary_policy_is_product"],
                "product_loss": d["product_loss"],
                "exploitability_initial": d["exploitability_initial"],
                "steps_to_within": d["steps_to_within"],
                "policies": d["policies"],
                "max_stage_gap": d["max_stage_gap"],
                "wall_seconds": res.wall_seconds,
                "cpu_seconds": res.cpu_seconds,
                "lp_calls": res.lp_calls,
                "stage_solves": res.stage_solves,
            }
        )
        print(f"[{formulation}] seed {seed}: policy value {res.policy_value[0].round(3).tolist()} "
              f"Q value {res.q_value[0].round(3).tolist()} max gain {max(d['exploitability'].values(), default=float('nan')):.3f} "
              f"wall {res.wall_seconds:.1f}s cpu {res.cpu_seconds:.1f}s", flush=True)
    return {"formulation": formulation, "steps": args.steps, "v_star": v_star.tolist(), "runs": runs}


def part_convergence(args) -> dict:
    game = two_player_game()
    v_star, _, _ = robust_value_iteration(game, tol=1e-9)
    out = []
    for seed in range(args.long_seeds):
        learner = RMAQ(game, seed=seed, reference_value=v_star, explore=args.explore)
        t0 = time.perf_counter()
        checkpoints, q_hist = [], []
        done = 0
        while done < args.long_steps:
            res = learner.run(args.chunk)
            done += args.chunk
            q_hist.append(res.history["q_value"])
            ex = res.exploitability["per_state"]
            checkpoints.append(
                {
                    "step": done,
                    "policy_value": res.policy_value[0].tolist(),
                    "q_value": res.q_value[0].tolist(),
                    "max_gain": max(ex.values()),
                    "gains": ex,
                    "wall_seconds": time.perf_counter() - t0,
                }
            )
            if args.partial is not None:  # a long run: keep what is done if it dies
                Path(args.partial).write_text(json.dumps({"seed": seed, "checkpoints": checkpoints}))
            print(f"seed {seed} step {done}: policy {res.policy_value[0].round(3).tolist()} Q {res.q_value[0].round(2).tolist()} "
                  f"max gain {max(ex.values()):.4f} ({time.perf_counter() - t0:.0f}s)", flush=True)
        qh = np.concatenate(q_hist)  # (episodes, N, S)
        ok = np.all(np.abs(qh - v_star[None]) <= 0.01 * np.abs(v_star[None]), axis=(1, 2))
        # first episode end from which the Q-derived values stay within 1%
        bad = np.flatnonzero(~ok)
        first = None if ok.size == 0 or not ok[-1] else int((bad[-1] + 2 if bad.size else 1) * learner.episode_length)
        out.append({"seed": seed, "steps_to_within_1pct": first, "checkpoints": checkpoints,
                    "q_value_per_episode": qh[:, 0].tolist()})
    _plot_convergence(out, v_star, learner.episode_length)
    return {"v_star": v_star.tolist(), "chunk": args.chunk, "runs": out}


def _plot_convergence(runs, v_star, episode_length) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for run in runs:
        cps = run["checkpoints"]
        if "q_value_per_episode" in run:
            qh = np.asarray(run["q_value_per_episode"])  # (episodes, S)
            steps = (np.arange(len(qh)) + 1) * episode_length
            axes[0].plot(steps, qh[:, 0], lw=1, label=f"Q-derived value, s0 (seed {run['seed']})")
        else:
            axes[0].plot([c["step"] for c in cps], [c["q_value"][0] for c in cps], "s-", label=f"Q-derived value, s0 (seed {run['seed']})")
        axes[0].plot([c["step"] for c in cps], [c["policy_value"][0] for c in cps], "o-", label=f"exact value of the learned policy, s0 (seed {run['seed']})")
        axes[1].semilogy([c["step"] for c in cps], [max(c["max_gain"], 1e-6) for c in cps], "o-", label=f"seed {run['seed']}")
    axes[0].axhline(v_star[0, 0], color="k", ls="--", lw=0.8, label="ṽ* = 50")
    axes[0].axhline(0.99 * v_star[0, 0], color="gray", ls=":", lw=0.8, label="ṽ* − 1%")
    axes[0].set_xlabel("RMAQ steps")
    axes[0].legend(fontsize=7)
    axes[0].set_title("values (γ = 0.99, lr 0.1)")
    axes[1].set_xlabel("RMAQ steps")
    axes[1].set_title("largest best-response gain of any player (real game)")
    axes[1].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:.0f}k")
    fig.tight_layout()
    path = ROOT / "docs" / "figures" / "rmaq_convergence.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


# ---- figure ------------------------------------------------------------------------------------
def _det(table):
    """Deterministic observation-based policy from {observed state: action}."""
    pi = np.zeros((2, 2))
    for o, a in table.items():
        pi[o, a] = 1.0
    return pi


def part_figure(args) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    game = two_player_game()
    res = RMAQ(game, seed=0, explore=args.explore).run(args.steps)
    policies = {f"RE (RMAQ, {args.steps} steps)": res.stage.agent_policies}
    long_res = None
    if args.figure_long_steps:
        long_res = RMAQ(game, seed=0, explore=args.explore).run(args.figure_long_steps)
        policies[f"RE (RMAQ, {args.figure_long_steps} steps)"] = long_res.stage.agent_policies
    policies.update({
        "RE (exact: uniform)": [np.full((2, 2), 0.5), np.full((2, 2), 0.5)],
        # the paper's NE pi*_1: player 1 always 1; player 2: 1 in s0, 0 in s1
        "NE of the unperturbed game": [_det({0: 1, 1: 1}), _det({0: 1, 1: 0})],
        # the paper does not define its deterministic baseline; this one ignores the observation
        # (every optimal deterministic pair has exactly one reacting player, i.e. is an NE like pi*_1)
        "deterministic baseline (both always 0)": [_det({0: 0, 1: 0}), _det({0: 0, 1: 0})],
    })
    # the sampled runs start in s0 like the exact ones
    env_game = dataclasses.replace(game, initial=np.array([1.0, 0.0]))
    ps = np.linspace(0, 1, 11)
    rows = []
    for name, pis in policies.items():
        T = product_team_table(game, pis)
        for p in ps:
            adv = [np.array([[1 - p, p], [1 - p, p]])] * 2
            acc, disc = attacked_returns(game, T, joint_adversary(game, adv), steps=1000, initial=np.array([1.0, 0.0]))
            sampled = []
            if args.episodes > 0:
                env = TabularMGSPAEnv(env_game, adversary_policy=np.stack(adv), max_steps=1000, seed=int(1000 * p) + 7)
                rng = np.random.default_rng(0)
                for _ in range(args.episodes):
                    sampled.append(_play(env, pis, rng))
            rows.append(
                {
                    "policy": name,
                    "p": float(p),
                    "accumulated": float(acc[0]),
                    "discounted": float(disc[0]),
                    "sampled_accumulated_mean": float(np.mean([s[0] for s in sampled])) if sampled else None,
                    "sampled_discounted_mean": float(np.mean([s[1] for s in sampled])) if sampled else None,
                }
            )
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name in policies:
        sel = [r for r in rows if r["policy"] == name]
        axes[0].plot(ps, [r["accumulated"] for r in sel], marker="o", label=name)
        axes[1].plot(ps, [r["discounted"] for r in sel], marker="o", label=name)
    axes[0].set_title("accumulated reward, 1000 steps (from s0)")
    axes[1].set_title("discounted reward (γ = 0.99), 1000 steps")
    for ax in axes:
        ax.set_xlabel("probability p that a state adversary flips the observation")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig_path = ROOT / "docs" / "figures" / "rmaq_attack.png"
    fig_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(fig_path, dpi=120)
    out = {"rows": rows, "figure": str(fig_path.relative_to(ROOT)), "re_policies": [p.tolist() for p in res.stage.agent_policies]}
    if long_res is not None:
        out["re_long_policies"] = [p.tolist() for p in long_res.stage.agent_policies]
        out["re_long_exploitability"] = long_res.exploitability["per_state"]
    out["re_exploitability"] = res.exploitability["per_state"]
    return out


def _play(env: TabularMGSPAEnv, pis, rng) -> tuple[float, float]:
    """One sampled episode through the torchrl env; agents act on ``(agents, "observation")``."""
    import torch

    td = env.reset()
    acc = disc = 0.0
    g = 1.0
    for _ in range(env.max_steps):
        obs = td["agents", "observation"].argmax(-1).numpy()
        acts = [int(rng.choice(2, p=pis[i][obs[i]])) for i in range(2)]
        td.set(("agents", "action"), torch.eye(2)[acts])
        td = env.step(td)
        r = float(td["next", "agents", "reward"][0, 0])
        acc += r
        disc += g * r
        g *= env.game.gamma
        td = td["next"]
    return acc, disc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("all", "table", "formulations", "convergence", "figure", "plot-convergence"), default="all")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=7500)
    ap.add_argument("--long-seeds", type=int, default=1)
    ap.add_argument("--long-steps", type=int, default=300000)
    ap.add_argument("--chunk", type=int, default=25000)
    ap.add_argument("--figure-long-steps", type=int, default=0, help="figure part: also a longer-trained RE")
    ap.add_argument("--partial", default=None, help="convergence part: file rewritten after every chunk")
    ap.add_argument("--explore", type=float, default=1.0)
    ap.add_argument("--episodes", type=int, default=3, help="sampled 1000-step runs per (policy, p) in the figure part")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    parts = ["table", "formulations", "figure"] if args.part == "all" else [args.part]
    for part in parts:
        t0 = time.perf_counter()
        if part == "table":
            result = part_table(args)
        elif part == "formulations":
            result = {f: part_table(args, formulation=f) for f in ("worst_state", "weighted", "per_state")}
        elif part == "convergence":
            result = part_convergence(args)
        elif part == "plot-convergence":  # re-plot from a --partial file (a run that did not finish)
            run = json.loads(Path(args.partial).read_text())
            _plot_convergence([run], np.full((2, 2), 50.0), 25)
            continue
        else:
            result = part_figure(args)
        result["wall_seconds_total"] = time.perf_counter() - t0
        result["machine"] = _machine()
        result["command"] = f"python benchmarks/rmaq_two_player.py --part {part} " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("part", "out", "partial")
        )
        (out / f"rmaq_{part}.json").write_text(json.dumps(result, indent=1))
        print(f"{part}: {result['wall_seconds_total']:.1f} s -> {out / f'rmaq_{part}.json'}", flush=True)


if __name__ == "__main__":
    main()
