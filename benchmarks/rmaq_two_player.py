"""Reproduce the paper's two-player RMAQ results: Table "Convergence Values", the attack figure, and more.

Parts (``--part``, default ``all`` = converged, table, figure):

* ``converged``: RMAQ with OUR default schedule (rescaled-linear visit-count step sizes, balanced
  exploration, stopping rule at ``--target`` exploitability, checked every ``--check-every`` steps,
  budget ``--max-steps``) for ``--seeds`` seeds at γ 0.99 / ε 1 (ṽ* = 50), γ 0.9 / ε 1 (5) and
  γ 0.99 / ε 0 (100): steps and wall/CPU time to the stop, exact value of the returned policy,
  every player's certified best-response gain (stochastic memoryless agent deviations included).
* ``table``: RMAQ with the paper's settings (7500 steps, lr 0.1, γ 0.99, 25-step episodes, uniform
  exploration) for ``--seeds`` seeds: exact value of the learned joint policy (the Table's "total
  discounted reward"), the Q-derived value, every player's best-response gain (certified, and the
  deterministic-only search for comparison), wall time per run.
* ``formulations``: the paper-setting runs with the other stage-game formulations.
* ``convergence``: seed 0 with the default schedule and with the paper's, evaluated every
  ``--chunk`` steps up to ``--long-steps``: Q-derived value, exact value, largest certified gain.
* ``figure``: the converged RE (default schedule, seed 0), the paper-setting 7500-step policy, the
  exact RE (uniform), the NE of the unperturbed game and a deterministic baseline played for 1000
  steps against state adversaries that flip the observation with probability p (both adversaries
  share that policy); accumulated and discounted reward against p, exact expectations plus the mean
  of ``--episodes`` sampled runs through :class:`~torchrl_mgspa.envs.tabular.TabularMGSPAEnv`.

Writes ``rmaq_<part>.json`` to ``--out`` and the figures to ``docs/figures/rmaq_*.png``.

Usage::

    python benchmarks/rmaq_two_player.py --part converged --seeds 5
    python benchmarks/rmaq_two_player.py --part table --seeds 5
    python benchmarks/rmaq_two_player.py --part convergence --long-steps 40000 --chunk 2500
    python benchmarks/rmaq_two_player.py --part figure --episodes 2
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
from torchrl_mgspa.rmaq import (
    PAPER_SETTINGS,
    RMAQ,
    attacked_returns,
    exploitability,
    joint_adversary,
    product_team_table,
    robust_value_iteration,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER = {k: v for k, v in PAPER_SETTINGS.items() if k != "steps"}
#: (gamma, epsilon, ṽ*, tolerance on the policy value) of issue 20's done-when
SETTINGS = [(0.99, 1.0, 50.0, 0.25), (0.9, 1.0, 5.0, 0.05), (0.99, 0.0, 100.0, 0.5)]


def _machine() -> str:
    import os

    return f"{os.cpu_count()}-core {platform.machine()} CPU, Python {platform.python_version()}, numpy {np.__version__}"


def part_table(args, formulation: str = "regret") -> dict:
    game = two_player_game()
    v_star, _, _ = robust_value_iteration(game, formulation=formulation, tol=1e-9)
    runs = []
    for seed in range(args.seeds):
        res = RMAQ(game, seed=seed, formulation=formulation, reference_value=v_star, **PAPER).run(PAPER_SETTINGS["steps"])
        d = res.to_dict(game)
        det = None
        if formulation != "per_state":  # the old, deterministic-only search: what issue 20 says under-reports
            det = exploitability(game, res.stage.agent_policies, res.stage.adversary_policies,
                                 agent_deviations="deterministic")["per_state"]
        runs.append(
            {
                "seed": seed,
                "exploitability_deterministic_search": det,
                "exploitability_lower": d["exploitability_lower"],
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
    return {"formulation": formulation, "settings": "paper", "steps": PAPER_SETTINGS["steps"], "v_star": v_star.tolist(),
            "searched": SEARCHED_NOTE, "runs": runs}


SEARCHED_NOTE = ("exploitability: per player, max over states of the best-response gain; agents: certified upper bound "
                 "over every stochastic memoryless observation-based policy; adversaries: exact MDP best response")


def part_converged(args) -> dict:
    out = []
    for gamma, epsilon, value, tol in SETTINGS:
        game = two_player_game(gamma=gamma, epsilon=epsilon)
        v_star, _, _ = robust_value_iteration(game, tol=1e-9)
        for seed in range(args.seeds):
            res = RMAQ(game, seed=seed, reference_value=v_star).run(
                args.max_steps, target_exploitability=args.target, check_every=args.check_every
            )
            d = res.to_dict(game)
            gap = float(np.abs(res.policy_value - value).max())
            row = {
                "gamma": gamma, "epsilon": epsilon, "v_star": value, "seed": seed,
                "steps": res.steps, "target_reached": res.target_reached,
                "wall_seconds": res.wall_seconds, "cpu_seconds": res.cpu_seconds,
                "policy_value": res.policy_value[0].tolist(), "q_value": res.q_value[0].tolist(),
                "max_value_error": gap, "value_tol": tol, "value_ok": gap <= tol,
                "exploitability": d["exploitability"], "exploitability_lower": d["exploitability_lower"],
                "max_exploitability": d["max_exploitability"], "exploitability_ok": d["max_exploitability"] <= 0.5,
                "exploitability_tol": d["exploitability_tol"], "checks": d["checks"], "policies": d["policies"],
                "max_stage_gap": d["max_stage_gap"], "product_loss": d["product_loss"],
                "team_policy_is_product": d["team_policy_is_product"],
                "adversary_policy_is_product": d["adversary_policy_is_product"],
            }
            out.append(row)
            print(f"γ {gamma} ε {epsilon} seed {seed}: {res.steps} steps, {res.wall_seconds:.1f} s wall, "
                  f"{res.cpu_seconds:.1f} s CPU, value {np.round(res.policy_value[0], 4).tolist()} (err {gap:.4f}), "
                  f"Q {np.round(res.q_value[0], 2).tolist()}, max gain {d['max_exploitability']:.4f} "
                  f"{'reached' if res.target_reached else 'NOT reached'}", flush=True)
    return {"settings": "default (rescaled step sizes, balanced exploration, stopping rule)",
            "target_exploitability": args.target, "check_every": args.check_every, "max_steps": args.max_steps,
            "searched": SEARCHED_NOTE, "runs": out,
            "all_ok": all(r["value_ok"] and r["exploitability_ok"] and r["target_reached"] for r in out)}


def part_convergence(args) -> dict:
    game = two_player_game()
    v_star, _, _ = robust_value_iteration(game, tol=1e-9)
    out = []
    for label, kw in (("default schedule", {}), ("paper's setting", PAPER)):
        learner = RMAQ(game, seed=0, reference_value=v_star, **kw)
        t0 = time.perf_counter()
        checkpoints, q_hist = [], []
        done = 0
        while done < args.long_steps:
            res = learner.run(args.chunk)
            done += args.chunk
            q_hist.append(res.history["q_value"])
            ex = res.exploitability["per_state"]
            checkpoints.append({"step": done, "policy_value": res.policy_value[0].tolist(), "q_value": res.q_value[0].tolist(),
                                "max_gain": max(ex.values()), "gains": ex, "wall_seconds": time.perf_counter() - t0})
            print(f"{label} step {done}: policy {res.policy_value[0].round(3).tolist()} Q {res.q_value[0].round(2).tolist()} "
                  f"max gain {max(ex.values()):.4f} ({time.perf_counter() - t0:.0f}s)", flush=True)
        qh = np.concatenate(q_hist)
        out.append({"label": label, "schedule": res.schedule, "checkpoints": checkpoints, "q_value_per_episode": qh[:, 0].tolist()})
    _plot_convergence(out, v_star, 25)
    return {"v_star": v_star.tolist(), "chunk": args.chunk, "searched": SEARCHED_NOTE, "runs": out}


def _plot_convergence(runs, v_star, episode_length) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for run in runs:
        cps = run["checkpoints"]
        qh = np.asarray(run["q_value_per_episode"])
        steps = (np.arange(len(qh)) + 1) * episode_length
        line, = axes[0].plot(steps, qh[:, 0], lw=1, label=f"Q-derived value, s0 ({run['label']})")
        axes[0].plot([c["step"] for c in cps], [c["policy_value"][0] for c in cps], "o", ms=3, color=line.get_color(),
                     label=f"exact value of the learned policy, s0 ({run['label']})")
        axes[1].semilogy([c["step"] for c in cps], [max(c["max_gain"], 1e-6) for c in cps], "o-", label=run["label"])
    axes[0].axhline(v_star[0, 0], color="k", ls="--", lw=0.8, label="ṽ*")
    axes[0].set_xlabel("RMAQ steps")
    axes[0].legend(fontsize=7)
    axes[0].set_title("values (γ = 0.99, ε = 1, seed 0)")
    axes[1].axhline(0.5, color="gray", ls=":", lw=0.8)
    axes[1].set_xlabel("RMAQ steps")
    axes[1].set_title("largest best-response gain of any player (certified)")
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
    res = RMAQ(game, seed=0).run(args.max_steps, target_exploitability=args.target, check_every=args.check_every)
    paper = RMAQ(game, seed=0, **PAPER).run(PAPER_SETTINGS["steps"])
    policies = {
        f"RE (RMAQ default, seed 0, stopped at {res.steps} steps)": res.stage.agent_policies,
        f"RMAQ, paper's setting ({PAPER_SETTINGS['steps']} steps)": paper.stage.agent_policies,
        "RE (exact: uniform)": [np.full((2, 2), 0.5), np.full((2, 2), 0.5)],
        # the paper's NE pi*_1: player 1 always 1; player 2: 1 in s0, 0 in s1
        "NE of the unperturbed game (π*₁)": [_det({0: 1, 1: 1}), _det({0: 1, 1: 0})],
        # the paper's "baseline (two players use deterministic policies)" is not specified; of the 16
        # deterministic pairs only the clean-game NEs fall with p (docs/rmaq.md), so: the main text's
        # pi*_2 (player 1 plays 0 under s0 and 1 under s1, player 2 always 0)
        "deterministic baseline (π*₂)": [_det({0: 0, 1: 1}), _det({0: 0, 1: 0})],
    }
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
    styles = ["o-", "s-", "--", "^-", "x:"]
    for name, style in zip(policies, styles):
        sel = [r for r in rows if r["policy"] == name]
        axes[0].plot(ps, [r["accumulated"] for r in sel], style, label=name)
        axes[1].plot(ps, [r["discounted"] for r in sel], style, label=name)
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
    return {"rows": rows, "figure": str(fig_path.relative_to(ROOT)),
            "re_policies": [p.tolist() for p in res.stage.agent_policies], "re_steps": res.steps,
            "re_exploitability": res.exploitability["per_state"], "re_wall_seconds": res.wall_seconds,
            "paper_policies": [p.tolist() for p in paper.stage.agent_policies],
            "paper_exploitability": paper.exploitability["per_state"], "searched": SEARCHED_NOTE}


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


def part_plot_checks(args) -> None:
    """docs/figures/rmaq_convergence.png from the records: the stopping rule's checks (largest certified gain
    every ``check_every`` steps) of the converged part at γ 0.99 / ε 1, and the paper-setting runs' gains."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    conv = json.loads((out / "rmaq_converged.json").read_text())
    tab_path = out / "rmaq_table.json"
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in conv["runs"]:
        if (r["gamma"], r["epsilon"]) != (0.99, 1.0):
            continue
        ax.semilogy([c["step"] for c in r["checks"]], [max(c["max_exploitability"], 1e-4) for c in r["checks"]], "o-", ms=3,
                    label=f"default schedule, seed {r['seed']} (stopped at {r['steps']})")
    if tab_path.exists():
        tab = json.loads(tab_path.read_text())
        gains = [max(r["exploitability"].values()) for r in tab["runs"]]
        ax.semilogy([tab["steps"]] * len(gains), gains, "kx", ms=8, label="paper's setting, seeds 0-4, at 7500 steps")
    ax.axhline(conv["target_exploitability"], color="gray", ls="--", lw=0.8, label=f"target {conv['target_exploitability']:g}")
    ax.axhline(0.5, color="gray", ls=":", lw=0.8, label="issue 20's bound 0.5")
    ax.set_xlabel("RMAQ steps")
    ax.set_ylabel("largest best-response gain of any player")
    ax.set_title("γ = 0.99, ε = 1 (ṽ* = 50): certified exploitability at each check")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = ROOT / "docs" / "figures" / "rmaq_convergence.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path.relative_to(ROOT)}")


_PLAYERS = ("agent_0", "agent_1", "adversary_0", "adversary_1")


def _print_table(header: list[str], rows) -> None:
    """A markdown table: the header, its rule, then one line per row of cells."""
    print("| " + " | ".join(header) + " |")
    print("|---" * len(header) + "|")
    for cells in rows:
        print("| " + " | ".join(cells) + " |")


def part_markdown(args) -> None:
    """Print docs/rmaq.md's tables from the JSON records in ``--out`` (what the other parts wrote)."""
    out = Path(args.out)

    def load(name):
        f = out / f"rmaq_{name}.json"
        return json.loads(f.read_text()) if f.exists() else None

    conv = load("converged")
    if conv:
        _print_table(
            ["γ, ε (ṽ*)", "seed", "steps", "wall s", "CPU s", "exact value (s0, s1)", "Q-derived (s0, s1)",
             "gains: agent_0, agent_1, adversary_0, adversary_1", "max gain", "value within tol, gain <= 0.5"],
            ([f"{r['gamma']}, {r['epsilon']:g} ({r['v_star']:g})", str(r["seed"]), str(r["steps"]),
              f"{r['wall_seconds']:.1f}", f"{r['cpu_seconds']:.1f}",
              f"{r['policy_value'][0]:.4f}, {r['policy_value'][1]:.4f}", f"{r['q_value'][0]:.2f}, {r['q_value'][1]:.2f}",
              ", ".join(f"{r['exploitability'][k]:.4f}" for k in _PLAYERS), f"{r['max_exploitability']:.4f}",
              f"{'yes' if r['value_ok'] else 'NO'}, {'yes' if r['exploitability_ok'] else 'NO'}"]
             for r in conv["runs"]))
        print(f"\nall met: {conv['all_ok']}; {conv['machine']}; {conv['wall_seconds_total']:.0f} s in total\n")
    tab = load("table")
    if tab:
        def table_row(r):
            d, pv, qv = r["exploitability_deterministic_search"], r["policy_value"]["agent_0"], r["q_value"]["agent_0"]
            return [str(r["seed"]), f"{pv['s0']:.3f}", f"{pv['s1']:.3f}", f"{qv['s0']:.2f}, {qv['s1']:.2f}",
                    ", ".join(f"{r['exploitability'][k]:.3f}" for k in _PLAYERS), f"{d['agent_0']:.3f}, {d['agent_1']:.3f}",
                    f"{'yes' if r['team_policy_is_product'] else 'no'}, {r['product_loss']:.3g}",
                    f"{r['cpu_seconds']:.1f}", f"{r['wall_seconds']:.1f}"]

        _print_table(["seed", "v(s0)", "v(s1)", "Q-derived (s0, s1)",
                      "certified gains: agent_0, agent_1, adversary_0, adversary_1", "agents, deterministic search only",
                      "product, product_loss", "CPU s", "wall s"], map(table_row, tab["runs"]))
        print(f"\n{tab['machine']}; {tab['wall_seconds_total']:.0f} s in total\n")
    fig = load("figure")
    if fig:
        names = list(dict.fromkeys(r["policy"] for r in fig["rows"]))
        def figure_cell(r):
            sm = "" if r["sampled_accumulated_mean"] is None else f" ({r['sampled_accumulated_mean']:.0f})"
            return f"{r['accumulated']:.1f} / {r['discounted']:.2f}{sm}"

        _print_table(["p", *names], ([f"{p:.1f}"] + [figure_cell(next(x for x in fig["rows"] if x["policy"] == n
                                                                      and x["p"] == p)) for n in names]
                                     for p in sorted({r["p"] for r in fig["rows"]})))
        print(f"\nRE stopped at {fig['re_steps']} steps, max gain {max(fig['re_exploitability'].values()):.4f}; "
              f"paper-setting max gain {max(fig['paper_exploitability'].values()):.4f}; {fig['machine']}; "
              f"{fig['wall_seconds_total']:.0f} s in total\n")
    cv = load("convergence")
    if cv:
        def checkpoint_cell(c):
            return (f"{c['policy_value'][0]:.3f}, {c['policy_value'][1]:.3f}; {c['q_value'][0]:.2f}, "
                    f"{c['q_value'][1]:.2f}; {c['max_gain']:.4f}")

        _print_table(["steps", *(f"{r['label']}: exact value (s0, s1), Q-derived (s0, s1), max gain" for r in cv["runs"])],
                     ([str(c0["step"])] + [checkpoint_cell(r["checkpoints"][k]) for r in cv["runs"]]
                      for k, c0 in enumerate(cv["runs"][0]["checkpoints"])))
        print(f"\n{cv['machine']}; {cv['wall_seconds_total']:.0f} s in total\n")
    form = load("formulations")
    if form:
        # The regret rows are the paper-setting table's first seeds: the same runs, not rerun here.
        blocks = [("regret (default)", (tab or {}).get("runs", [])[:len(form["worst_state"]["runs"])])]
        blocks += [(f, form[f]["runs"]) for f in ("worst_state", "weighted", "per_state")]

        def formulation_row(name, r):
            pv, qv = r["policy_value"]["agent_0"], r["q_value"]["agent_0"]
            gain = ("n/a (not an MG-SPA policy)" if r["exploitability_deterministic_search"] is None
                    else f"{max(r['exploitability'].values()):.2f}")
            return [name, str(r["seed"]), f"{pv['s0']:.3f}, {pv['s1']:.3f}", f"{qv['s0']:.2f}, {qv['s1']:.2f}", gain,
                    f"{r['cpu_seconds']:.1f}"]

        _print_table(["formulation", "seed", "exact value (s0, s1)", "Q-derived value (s0, s1)",
                      "largest certified best-response gain", "CPU s"],
                     (formulation_row(name, r) for name, runs in blocks for r in runs))
        print(f"\n{form['machine']}; {form['wall_seconds_total']:.0f} s in total\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("all", "converged", "table", "formulations", "convergence", "figure", "markdown",
                                       "plot-checks"),
                    default="all", help="markdown: print docs/rmaq.md's tables from the JSON records in --out; "
                    "plot-checks: docs/figures/rmaq_convergence.png from the records")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--max-steps", type=int, default=200000, help="budget of the default-schedule runs")
    ap.add_argument("--target", type=float, default=0.1, help="stopping rule: target exploitability")
    ap.add_argument("--check-every", type=int, default=1000)
    ap.add_argument("--long-steps", type=int, default=40000)
    ap.add_argument("--chunk", type=int, default=2500)
    ap.add_argument("--episodes", type=int, default=2, help="sampled 1000-step runs per (policy, p) in the figure part")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    out = Path(args.out)
    if args.part in ("markdown", "plot-checks"):
        (part_markdown if args.part == "markdown" else part_plot_checks)(args)
        return
    out.mkdir(parents=True, exist_ok=True)
    parts = ["converged", "table", "figure"] if args.part == "all" else [args.part]
    for part in parts:
        t0 = time.perf_counter()
        if part == "converged":
            result = part_converged(args)
        elif part == "table":
            result = part_table(args)
        elif part == "formulations":
            result = {f: part_table(args, formulation=f) for f in ("worst_state", "weighted", "per_state")}
        elif part == "convergence":
            result = part_convergence(args)
        else:
            result = part_figure(args)
        result["wall_seconds_total"] = time.perf_counter() - t0
        result["machine"] = _machine()
        result["command"] = f"python benchmarks/rmaq_two_player.py --part {part} " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("part", "out")
        )
        (out / f"rmaq_{part}.json").write_text(json.dumps(result, indent=1))
        print(f"{part}: {result['wall_seconds_total']:.1f} s -> {out / f'rmaq_{part}.json'}", flush=True)


if __name__ == "__main__":
    main()
