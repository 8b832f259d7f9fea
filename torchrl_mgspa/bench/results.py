"""Rows, aggregates, Markdown tables and figures of a benchmark directory.

One row per scenario × method × seed × test condition (and team: MPE scenarios with two teams, e.g.
PD's ``adversary`` and ``agent`` groups, give one row per team). Aggregates are over seeds: the mean
of the per-seed mean episode rewards with a 95% Student-t confidence interval; with one seed there is
no interval and the tables say so. Rewards are raw episode rewards (sum over 25 steps of the team's
mean agent reward); the paper adds +100 in its figures, we do NOT.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from torchrl_mgspa.bench.grid import ALGO_VARIANTS, CONDITIONS, EPSILONS, SIGMAS

__all__ = ["aggregate", "collect_rows", "report_markdown", "write_figures", "write_rows"]

LABELS = {"rmaac-linear": "RM1", "rmaac-gaussian": "RM2", "maddpg": "MA", "m3ddpg": "M3",
          "rmaac-linear-qsa": "RM1-qsa", "rmaac-linear@h4": "RM1-h4", "maddpg-noise": "MA-noise"}
ROW_FIELDS = ["kind", "commit", "scenario", "method", "seed", "condition", "team", "mean_reward", "var_reward",
              "episodes", "attack",
              "epsilon", "sigma", "adversary_from", "run_dir", "train_log", "eval_log", "eval_wall_s",
              "train_wall_s", "br_episodes", "br_stopped"]


def _records(out_dir: Path) -> dict[str, dict]:
    recs = {}
    for p in sorted((out_dir / "jobs").glob("*.json")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        recs[rec.get("id", p.stem)] = rec
    return recs


def collect_rows(out_dir: str | Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """``(rows, failures)`` from the job records under ``out_dir/jobs``."""
    out = Path(out_dir)
    recs = _records(out)
    trains = {r["job"]["run_dir"]: r for r in recs.values() if r.get("job", {}).get("kind") == "train"}
    rows, failures = [], []
    for rid, rec in recs.items():
        job = rec.get("job", {})
        if rec.get("status") != "ok":
            failures.append({"id": rid, "kind": job.get("kind"), "status": rec.get("status"),
                             "error": rec.get("error")})
            continue
        if job.get("kind") not in ("eval", "ref"):
            continue
        res = rec["result"]
        tr = rec if job["kind"] == "ref" else trains.get(job["run_dir"], {})
        tres = tr.get("result", {}) if job["kind"] == "eval" else {"config": job.get("train")}
        for team, t in res["teams"].items():
            br = res.get("best_response") or {}
            rows.append({
                "kind": job["kind"], "commit": (rec.get("commit") or {}).get("sha"),
                "scenario": job["scenario"], "method": job["variant"], "seed": job["seed"],
                "condition": job["condition"]["name"], "team": team, "mean_reward": t["mean_reward"],
                "var_reward": t["var_reward"], "episodes": res["episodes"], "attack": res["attack"],
                "epsilon": res.get("epsilon"), "sigma": res.get("sigma"), "adversary_from": res.get("adversary_from"),
                "run_dir": job["run_dir"], "train_log": tres.get("log"), "eval_log": res.get("log"),
                "eval_wall_s": rec.get("wall_s"), "train_wall_s": tr.get("wall_s"),
                "br_episodes": br.get("episodes"), "br_stopped": br.get("stopped"),
                "config": tres.get("config"), "versions": rec.get("versions"),
            })
    rows.sort(key=lambda r: (r["scenario"], r["method"], r["condition"], r["team"], r["seed"]))
    return rows, failures


def write_rows(out_dir: str | Path, rows: list[dict], failures: list[dict]) -> dict[str, Path]:
    """``results.jsonl`` (everything, config and versions included), ``results.csv`` (flat), ``failures.jsonl``."""
    out = Path(out_dir)
    paths = {"jsonl": out / "results.jsonl", "csv": out / "results.csv", "failures": out / "failures.jsonl"}
    paths["jsonl"].write_text("".join(json.dumps(r, default=str) + "\n" for r in rows))
    with paths["csv"].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=ROW_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    paths["failures"].write_text("".join(json.dumps(r) + "\n" for r in failures))
    return paths


def _t975(dof: int) -> float:
    from scipy.stats import t

    return float(t.ppf(0.975, dof))


def aggregate(rows: Iterable[Mapping[str, Any]]) -> dict[tuple, dict[str, Any]]:
    """``(scenario, method, condition, team) -> {n, mean, ci95, var}`` over seeds (``ci95`` None for n = 1)."""
    groups: dict[tuple, list[Mapping]] = defaultdict(list)
    for r in rows:
        groups[(r["scenario"], r["method"], r["condition"], r["team"])].append(r)
    out = {}
    for key, rs in groups.items():
        means = [float(r["mean_reward"]) for r in rs]
        n = len(means)
        mean = sum(means) / n
        ci = None
        if n > 1:
            sd = math.sqrt(sum((m - mean) ** 2 for m in means) / (n - 1))
            ci = _t975(n - 1) * sd / math.sqrt(n)
        out[key] = {"n": n, "mean": mean, "ci95": ci, "var": sum(float(r["var_reward"]) for r in rs) / n,
                    "seeds": sorted(r["seed"] for r in rs)}
    return out


def _fmt(a: Mapping[str, Any] | None, what: str = "mean") -> str:
    if a is None:
        return "–"
    if what == "var":
        return f"{a['var']:.2f}"
    return f"{a['mean']:.2f}" + (f" ± {a['ci95']:.2f}" if a["ci95"] is not None else "")


def _methods(rows) -> list[str]:
    present = {r["method"] for r in rows}
    order = [m for m in ALGO_VARIANTS if m in present]
    return order + sorted(present - set(order))


def _table(agg, rows, conditions: list[str], what: str = "mean", methods: list[str] | None = None) -> str:
    methods = methods or [m for m in _methods(rows) if "@" not in m]
    teams = sorted({(r["scenario"], r["team"]) for r in rows})
    head = "| scenario | team | condition | " + " | ".join(LABELS.get(m, m) for m in methods) + " |"
    lines = [head, "|" + "---|" * (3 + len(methods))]
    for scen, team in teams:
        for c in conditions:
            cells = [agg.get((scen, m, c, team)) for m in methods]
            if all(x is None for x in cells):
                continue
            best = _best(cells) if what == "mean" else _lowest_var(cells)
            txt = [(f"**{_fmt(x, what)}**" if i == best else _fmt(x, what)) for i, x in enumerate(cells)]
            lines.append(f"| {scen} | {team} | {c} | " + " | ".join(txt) + " |")
    return "\n".join(lines) if len(lines) > 2 else "_no rows for these conditions_"


def _best(cells) -> int | None:
    vals = [(x["mean"], i) for i, x in enumerate(cells) if x is not None]
    return max(vals)[1] if len(vals) > 1 else None


def _lowest_var(cells) -> int | None:
    vals = [(x["var"], i) for i, x in enumerate(cells) if x is not None]
    return min(vals)[1] if len(vals) > 1 else None


def claims(agg, rows) -> dict[str, Any]:
    """Counts behind the paper's claims, computed from the aggregates (no judgement beyond the counts)."""
    scen_team = sorted({(r["scenario"], r["team"]) for r in rows})
    base = ["maddpg", "m3ddpg"]
    out: dict[str, Any] = {}

    def cells(cond: str, rm: str):
        """(scenario, team, RMAAC aggregate, baseline aggregates) where all of them exist."""
        for s, t in scen_team:
            rmv = agg.get((s, rm, cond, t))
            bs = [agg.get((s, b, cond, t)) for b in base]
            if rmv is not None and all(b is not None for b in bs):
                yield s, t, rmv, bs

    def wins(cond: str, rm: str) -> tuple[int, int, list[str]]:
        won = total = 0
        detail = []
        for s, t, rmv, bs in cells(cond, rm):
            total += 1
            ok = all(rmv["mean"] > b["mean"] for b in bs)
            won += ok
            detail.append(f"{s}/{t}: {LABELS.get(rm, rm)} {rmv['mean']:.2f} vs MA {bs[0]['mean']:.2f}, "
                          f"M3 {bs[1]['mean']:.2f} -> {'higher' if ok else 'not higher'}")
        return won, total, detail

    def low_var(cond: str, rm: str) -> tuple[int, int]:
        won = total = 0
        for _, _, rmv, bs in cells(cond, rm):
            total += 1
            won += all(rmv["var"] < b["var"] for b in bs)
        return won, total

    for rm in ("rmaac-linear", "rmaac-gaussian"):
        for cond in ("trained", "clean", "random", "best-response", "critic", "mad"):
            out[f"{rm}/{cond}/beats_both"] = wins(cond, rm)
        out[f"{rm}/trained/lowest_var"] = low_var("trained", rm)
    hist = {}
    for s, t in scen_team:
        h = [k for k in agg if k[0] == s and k[3] == t and "@h" in k[1] and k[2] == "trained"]
        for k in h:
            m1 = agg.get((s, "rmaac-linear", "trained", t))
            if m1 is not None:
                hist[f"{s}/{t}"] = (agg[k]["mean"], m1["mean"])
    out["history"] = hist
    return out


def report_markdown(out_dir: str | Path, rows: list[dict], failures: list[dict], *,
                    figures: Mapping[str, str] | None = None, command: str | None = None,
                    wall_s: float | None = None) -> str:
    """The Markdown report of a benchmark directory (tables, claim counts, failures)."""
    agg = aggregate(rows)
    seeds = sorted({r["seed"] for r in rows})
    n_seeds = len(seeds)
    lines = ["# Benchmark results", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    if wall_s is not None:
        lines += [f"Wall time of this invocation: {wall_s:.0f} s", ""]
    recs = _records(Path(out_dir))
    job_s = {k: sum(float(r.get("wall_s") or 0) for r in recs.values() if r.get("job", {}).get("kind") == k)
             for k in ("train", "eval")}
    lines += [f"Summed wall time of the jobs (whenever they ran, cached ones included): training "
              f"{job_s['train']:.0f} s, evaluation {job_s['eval']:.0f} s", ""]
    if rows:
        v = rows[0].get("versions") or {}
        lines += [f"Versions: {', '.join(f'{k} {x}' for k, x in v.items())}", ""]
        eps = sorted({r["episodes"] for r in rows})
        lines += [f"Seeds: {seeds}; test episodes per condition: {eps}. Rewards are raw episode rewards "
                  "(no +100 offset).", ""]
    if n_seeds < 2:
        lines += ["**One seed only: no confidence interval exists; the numbers are single runs.**", ""]
    else:
        lines += [f"Cells: mean over {n_seeds} seeds ± 95% Student-t confidence half-width.", ""]
    conds = [c for c in CONDITIONS if any(r["condition"] == c for r in rows)]
    sections = [
        ("Mean episode reward: clean, random (N(0,1)), RMAAC-trained ('optimal') perturbation (cf. fig_test_mean, "
         "fig_test_mean_no, fig_test_mean_random)", ["clean", "random", "trained"], "mean"),
        ("Variance of the episode reward (cf. tab_test_var, tab_test_var_no, tab_test_var_random); "
         "bold = lowest", ["trained", "clean", "random"], "var"),
        ("ε sweep of the trained attack", [c for c in conds if CONDITIONS[c].family == "eps"], "mean"),
        ("σ sweep of s + N(0, σ²) (fixed-gaussian)", [c for c in conds if CONDITIONS[c].family == "sigma"], "mean"),
        ("Formats f3 (non-optimal adversary + N(b,1)), f4 (uniform), f5 (= random), f6 (Laplace)",
         [c for c in conds if CONDITIONS[c].family == "format"], "mean"),
        ("Worst-case attacks within the same ε (beside the paper's 'trained')",
         ["trained"] + [c for c in conds if CONDITIONS[c].family == "worst-case"], "mean"),
    ]
    for title, cs, what in sections:
        if not cs:
            continue
        lines += [f"## {title}", "", _table(agg, rows, cs, what), ""]
    hist_methods = [m for m in _methods(rows) if "@h" in m]
    if hist_methods:
        lines += ["## History ablation (cf. tab_hisotry): RMAAC-linear h>1 vs h=1, each under its own state "
                  "adversaries", "",
                  _table(agg, rows, ["clean", "trained"], "mean", methods=["rmaac-linear", *hist_methods]), ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{k}]({v})" for k, v in figures.items()] + [""]
    c = claims(agg, rows)
    lines += ["## Claim counts (RMAAC strictly above BOTH baselines, per scenario × team)", ""]
    for k, v in c.items():
        if k == "history":
            continue
        if isinstance(v, tuple) and len(v) == 3 and v[1]:
            lines.append(f"- {k}: {v[0]}/{v[1]}")
        elif isinstance(v, tuple) and len(v) == 2 and v[1]:
            lines.append(f"- {k}: {v[0]}/{v[1]} (lowest variance)")
    if c["history"]:
        lines.append("- history (h>1 mean vs h=1 mean, trained): " + "; ".join(
            f"{k}: {a:.2f} vs {b:.2f}" for k, (a, b) in c["history"].items()))
    lines.append("")
    if failures:
        lines += ["## Failed or skipped jobs", ""] + [f"- {f['id']} ({f['status']}): {f['error']}" for f in failures]
        lines.append("")
    return "\n".join(lines)


def write_figures(rows: list[dict], fig_dir: str | Path, *, prefix: str = "results_") -> dict[str, str]:
    """Bar charts (clean/random/trained, worst-case) and sweep curves; returns ``{name: path}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    agg = aggregate(rows)
    methods = [m for m in _methods(rows) if "@" not in m]
    teams = sorted({(r["scenario"], r["team"]) for r in rows})
    out = {}

    def bars(name: str, conds: list[str], title: str) -> None:
        conds = [c for c in conds if any(r["condition"] == c for r in rows)]
        if not conds or not teams:
            return
        fig, axes = plt.subplots(1, len(teams), figsize=(3.2 * len(teams), 3.2), squeeze=False)
        width = 0.8 / max(1, len(methods))
        for ax, (s, t) in zip(axes[0], teams):
            for i, m in enumerate(methods):
                xs, ys, es = [], [], []
                for j, c in enumerate(conds):
                    a = agg.get((s, m, c, t))
                    if a is None:
                        continue
                    xs.append(j + i * width)
                    ys.append(a["mean"])
                    es.append(a["ci95"] or 0.0)
                ax.bar(xs, ys, width, yerr=es if any(es) else None, label=LABELS.get(m, m))
            ax.set_xticks([j + 0.4 - width / 2 for j in range(len(conds))], conds, rotation=30, fontsize=7)
            ax.set_title(f"{s} / {t}", fontsize=8)
            ax.tick_params(axis="y", labelsize=7)
        axes[0][0].set_ylabel("mean episode reward (raw)", fontsize=8)
        axes[0][-1].legend(fontsize=7)
        fig.suptitle(title, fontsize=9)
        fig.tight_layout()
        path = fig_dir / f"{prefix}{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out[name] = str(path)

    def curves(name: str, family: str, values, label: str) -> None:
        conds = [c for c in CONDITIONS if CONDITIONS[c].family == family and any(r["condition"] == c for r in rows)]
        if not conds:
            return
        xs_all = {c: (CONDITIONS[c].epsilon if family == "eps" else CONDITIONS[c].sigma) for c in conds}
        fig, axes = plt.subplots(1, len(teams), figsize=(3.2 * len(teams), 3.0), squeeze=False)
        for ax, (s, t) in zip(axes[0], teams):
            for m in methods:
                pts = [(xs_all[c], agg[(s, m, c, t)]) for c in conds if (s, m, c, t) in agg]
                if pts:
                    ax.errorbar([p[0] for p in pts], [p[1]["mean"] for p in pts],
                                yerr=[p[1]["ci95"] or 0.0 for p in pts], marker="o", label=LABELS.get(m, m))
            ax.set_xscale("log")
            ax.set_xlabel(label, fontsize=8)
            ax.set_title(f"{s} / {t}", fontsize=8)
            ax.tick_params(labelsize=7)
        axes[0][0].set_ylabel("mean episode reward (raw)", fontsize=8)
        axes[0][-1].legend(fontsize=7)
        fig.tight_layout()
        path = fig_dir / f"{prefix}{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out[name] = str(path)

    bars("main", ["clean", "random", "trained"], "clean / random N(0,1) / RMAAC-trained perturbation")
    bars("worstcase", ["trained", "best-response", "critic", "mad"], "worst-case attacks within the same ε")
    bars("formats", ["f3", "f4", "random", "f6"], "perturbation formats f3-f6 (f5 = random)")
    curves("eps", "eps", EPSILONS, "ε of the trained attack")
    curves("sigma", "sigma", SIGMAS, "σ of s + N(0, σ²)")
    return out
