"""docs/results.md from the ``core`` store alone: tables with 95 % confidence intervals over seeds,
a verdict per claim of the paper, learning curves, state-adversary diagnostics and the best
response's plateau.

Conventions (said again in the report):

- A reward is a raw episode reward: Σ over the 25 steps of the mean reward of a team's agents. The
  paper adds +100 to its figures; nothing here does. ``all`` is the mean over every agent of the
  scenario (teams weighted by their agent counts), the paper's "mean episode reward of the agents".
- A cell is the mean over seeds of each seed's 400-episode test mean, ± the half-width of the 95 %
  Student-t interval over seeds. A comparison of two methods is paired by seed (the same seed's
  state adversaries attack both) and is called a difference only when the 95 % interval of the
  paired difference excludes 0.
- ``worst-case`` is, per seed and team, the lowest of the best-response, critic and MAD attacks.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from torchrl_mgspa.bench.grid import PROFILES, TEAM_GAMES
from torchrl_mgspa.bench.results import LABELS, _t975, collect_rows

__all__ = ["AGENTS", "CLAIMS", "derived_rows", "interval", "paired_difference", "untrained_reference", "verdict",
           "write_core_report"]

#: Agents per team of the core scenarios (tests/test_core_report.py checks it against the envs).
AGENTS: dict[str, dict[str, int]] = {
    "cc": {"agent": 2}, "cn": {"agent": 3}, "pd": {"adversary": 1, "agent": 2}, "ka": {"adversary": 1, "agent": 1},
    "pp": {"adversary": 3, "agent": 1},
}
#: The worst case's attacks: torchrl_mgspa.evaluation.WORST_CASE_ATTACKS, restated (a test checks) so that the
#: report reads the store without importing torch.
WORST = ("best-response", "critic", "mad")
#: The attacks that read only the policy (the critic attack descends the attacked run's own critic).
POLICY_ATTACKS = ("best-response", "mad")
#: Conditions whose team rows come from separate tests (one per team), so no ``all`` row is derived.
PER_TEAM_ONLY = ("vs-untrained",)
BASELINES = ("maddpg", "m3ddpg")
#: The methods in the order of the tables (and the colours of the figures).
METHOD_ORDER = ("rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg", "rmaac-linear-qsa", "maddpg-noise",
                "rmaac-linear@h4")
CORE_SCENARIOS = ("cc", "cn", "pd", "ka", "pp")
#: The ablations tested under every core condition (the history runs are named ``rmaac-linear@h<h>``).
ABLATIONS = ("rmaac-linear-qsa", "maddpg-noise")

#: The paper's claims checked here: (id, what the paper says, RMAAC variant, condition, the scenarios it claims).
CLAIMS: tuple[tuple[str, str, str, str, tuple[str, ...]], ...] = (
    ("fig_test_mean (f1)", "Under the optimally perturbed environment (RM1's state adversaries, f1) RM1 gets the "
     "highest mean reward in every scenario but keep-away.", "rmaac-linear", "trained", ("cc", "cn", "pd", "pp")),
    ("fig_test_mean (f2)", "Under the optimally perturbed environment (RM2's state adversaries, f2) RM2 gets the "
     "highest mean reward in every scenario.", "rmaac-gaussian", "trained-f2", CORE_SCENARIOS),
    ("fig_test_mean_no", "In a clean environment RMAAC beats both baselines only in predator-prey.",
     "rmaac-linear", "clean", ("pp",)),
    ("fig_test_mean_random", "Under random N(0, I) noise RMAAC beats both baselines in CC, KA and PP.",
     "rmaac-linear", "random", ("cc", "ka", "pp")),
)


def interval(values: Sequence[float]) -> tuple[float, float | None]:
    """``(mean, 95 % Student-t half-width)``; the half-width is None for fewer than two values."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, _t975(n - 1) * sd / math.sqrt(n)


def derived_rows(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows plus, per (scenario, method, seed, condition), the ``all`` team (mean over every agent,
    when every team is there), and per seed and team the ``worst-case`` condition (all three attacks there)
    and ``worst-policy``, the lowest of the attacks that read only the policy (:data:`POLICY_ATTACKS`)."""
    rows = [dict(r) for r in rows]
    out = list(rows)
    by_cell: dict[tuple, dict[str, Mapping]] = defaultdict(dict)
    for r in rows:
        by_cell[(r["scenario"], r["method"], r["seed"], r["condition"])][r["team"]] = r
    for (scen, method, seed, cond), teams in by_cell.items():
        if cond in PER_TEAM_ONLY:
            continue  # each team's row comes from its own test: their mean is no test's reward
        counts = AGENTS.get(scen)
        if counts and set(teams) == set(counts) and len(counts) > 1:
            n = sum(counts.values())
            out.append({**next(iter(teams.values())), "team": "all", "var_reward": None,
                        "mean_reward": sum(counts[t] * float(teams[t]["mean_reward"]) for t in counts) / n})
        elif counts and set(teams) == set(counts):
            out.append({**teams[next(iter(counts))], "team": "all"})
    by_team: dict[tuple, dict[str, Mapping]] = defaultdict(dict)
    for r in out:
        if r["condition"] in WORST:
            by_team[(r["scenario"], r["method"], r["seed"], r["team"])][r["condition"]] = r
    for key, conds in by_team.items():
        if set(conds) == set(WORST):
            low = min(conds.values(), key=lambda r: float(r["mean_reward"]))
            out.append({**low, "condition": "worst-case", "worst_attack": low["condition"]})
            low = min((conds[c] for c in POLICY_ATTACKS), key=lambda r: float(r["mean_reward"]))
            out.append({**low, "condition": "worst-policy", "worst_attack": low["condition"]})
    return out


def _index(rows: Iterable[Mapping[str, Any]]) -> dict[tuple, dict[int, Mapping]]:
    idx: dict[tuple, dict[int, Mapping]] = defaultdict(dict)
    for r in rows:
        idx[(r["scenario"], r["method"], r["condition"], r["team"])][int(r["seed"])] = r
    return idx


def paired_difference(idx, scen: str, a: str, b: str, cond: str, team: str = "all", *, what: str = "mean_reward",
                      cond_b: str | None = None) -> dict[str, Any] | None:
    """Mean and 95 % half-width over seeds of ``a − b`` (seeds where both exist); None without a common seed."""
    ra, rb = idx.get((scen, a, cond, team), {}), idx.get((scen, b, cond_b or cond, team), {})
    seeds = sorted(set(ra) & set(rb))
    if not seeds:
        return None
    diffs = [float(ra[s][what]) - float(rb[s][what]) for s in seeds]
    mean, half = interval(diffs)
    return {"n": len(seeds), "mean": mean, "ci95": half, "seeds": seeds}


def _sign(d: Mapping[str, Any] | None) -> int | None:
    """+1 / −1 when the 95 % interval excludes 0, 0 when it does not, None when it cannot be said."""
    if d is None or d["ci95"] is None:
        return None
    if d["mean"] - d["ci95"] > 0:
        return 1
    if d["mean"] + d["ci95"] < 0:
        return -1
    return 0


def verdict(signs_claimed: Mapping[str, Sequence[int | None]], claimed: Iterable[str]) -> str:
    """Turns, per scenario, the signs of RMAAC − each baseline into the claim's verdict.

    ``signs_claimed``: scenario -> signs of the paired differences (one per baseline); a claimed
    scenario missing from it has not run yet. A scenario supports the claim when every sign is +1
    (RMAAC above both baselines with 95 % confidence) and contradicts it when some sign is −1. The
    claim is *refuted* as soon as some claimed scenario contradicts it (one counterexample is enough,
    whatever the scenarios still open), *undecided* while some claimed scenario has not run or has
    fewer than two seeds, *reproduced* when every claimed scenario supports it and *not reproduced*
    otherwise (the intervals include 0 somewhere). The parenthesis names the scenarios behind it,
    and those that support the claim where it is refuted or not reproduced.
    """
    claimed = list(claimed)
    not_run = [s for s in claimed if s not in signs_claimed]
    few = [s for s in claimed if s in signs_claimed and any(x is None for x in signs_claimed[s])]
    against = [s for s in claimed if -1 in signs_claimed.get(s, ())]
    supported = [s for s in claimed if s in signs_claimed and all(x == 1 for x in signs_claimed[s])]
    with_support = f"; supported in: {', '.join(supported)}" if supported else ""
    still_open = "; ".join(([f"not run yet: {', '.join(not_run)}"] if not_run else [])
                           + ([f"fewer than two seeds: {', '.join(few)}"] if few else []))
    if against:
        return (f"refuted (against it: {', '.join(against)}" + with_support
                + (f"; {still_open}" if still_open else "") + ")")
    if not_run:
        return f"undecided (scenarios not run yet: {', '.join(not_run)})"
    if few:
        return f"undecided (fewer than two seeds in some claimed scenario: {', '.join(few)})"
    if len(supported) == len(claimed):
        return "reproduced"
    return "not reproduced (intervals include 0 in: " + ", ".join(
        s for s in claimed if s not in supported) + with_support + ")"


def _fmt(mean: float | None, half: float | None, digits: int = 2) -> str:
    if mean is None:
        return "–"
    return f"{mean:.{digits}f}" + (f" ± {half:.{digits}f}" if half is not None else "")


def _not_above(d: Mapping[str, Any]) -> str:
    """A finding's tail: the paired difference to the untrained networks and why it is one."""
    why = "fewer than two seeds, no interval" if d["ci95"] is None else \
        "**below** the untrained networks with 95 % confidence" if d["mean"] + d["ci95"] < 0 else \
        "not above the untrained networks with 95 % confidence"
    return f"{_fmt(d['mean'], d['ci95'])} over {d['n']} seed(s): {why}"


def _by_seed(idx, scen: str, a: str, b: str, cond: str, team: str = "all", *, cond_b: str = "clean") -> str:
    """A finding's seed-by-seed tail: in how many seeds ``a`` (under ``cond``) is above or below ``b`` (under
    ``cond_b``) with 95 % confidence over that seed's test episodes (normal, unpaired, from each row's
    variance). The seed-level interval multiplies the seed-to-seed spread by Student's t (4.30 at n = 3),
    so a method that learns in every seed by different amounts can still be a finding; this says which."""
    ra, rb = idx.get((scen, a, cond, team), {}), idx.get((scen, b, cond_b, team), {})
    signs = []
    for seed in sorted(set(ra) & set(rb)):
        x, y = ra[seed], rb[seed]
        if x.get("var_reward") is None or y.get("var_reward") is None or not x.get("episodes") or not y.get("episodes"):
            return ""
        se = math.sqrt(float(x["var_reward"]) / max(int(x["episodes"]) - 1, 1)
                       + float(y["var_reward"]) / max(int(y["episodes"]) - 1, 1))
        d = float(x["mean_reward"]) - float(y["mean_reward"])
        signs.append(_sign({"mean": d, "ci95": 1.96 * se}))
    if not signs:
        return ""
    return (f"; seed by seed (each seed's test episodes, 95 %): above in {signs.count(1)}, below in "
            f"{signs.count(-1)}, of {len(signs)}")


def _cell(idx, scen, method, cond, team="all", what="mean_reward") -> tuple[float | None, float | None, int]:
    seeds = idx.get((scen, method, cond, team), {})
    vals = [float(r[what]) for r in seeds.values() if r.get(what) is not None]
    if not vals:
        return None, None, 0
    m, h = interval(vals)
    return m, h, len(vals)


def _table(idx, scenarios, methods, conds, team="all", what="mean_reward") -> list[str]:
    head = "| scenario | condition | " + " | ".join(LABELS.get(m, m) for m in methods) + " |"
    lines = [head, "|" + "---|" * (2 + len(methods))]
    for scen in scenarios:
        for cond in conds:
            cells = [_cell(idx, scen, m, cond, team, what) for m in methods]
            if all(c[0] is None for c in cells):
                continue
            txt = [f"{_fmt(c[0], c[1])} (n={c[2]})" if c[0] is not None else "–" for c in cells]
            lines.append(f"| {scen} | {cond} | " + " | ".join(txt) + " |")
    return lines


#: The perturbation each method trained under, as a test condition (MADDPG and M3DDPG trained clean:
#: their ``trained`` row is the same seed's RM1 state adversaries, for contrast).
OWN_ATTACK = {"rmaac-linear": "trained", "rmaac-gaussian": "trained-f2", "maddpg": "trained", "m3ddpg": "trained"}


def own_attack_section(idx, scenarios: Sequence[str], methods: Sequence[str]) -> list[str]:
    """The test reward under the trained state adversaries minus the clean one, paired by seed, per
    scenario and team: whether a policy does better WITH the perturbation RMAAC trained it under."""
    rows, above = [], []
    for s in scenarios:
        for team in ["all", *(sorted(AGENTS.get(s, {})) if s in TEAM_GAMES else [])]:
            cells = []
            for m in methods:
                d = paired_difference(idx, s, m, m, OWN_ATTACK[m], team, cond_b="clean")
                cells.append("–" if d is None else f"{_fmt(d['mean'], d['ci95'])} (n={d['n']})")
                if d is not None and m.startswith("rmaac") and _sign(d) == 1:
                    above.append(f"{s}/{LABELS.get(m, m)}" + ("" if team == "all" else f" ({team})"))
            if any(c != "–" for c in cells):
                rows.append(f"| {s} | {team} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    return ["### Are RMAAC's agents tuned to their own state adversaries?", "",
            "RMAAC trains its agents only on perturbed observations s + b, and its state adversaries saturate "
            "(|b| close to ε, most signs kept from one probe to the next: diagnostics below; how much b depends on "
            "the state: next section), so a clean "
            "observation lies off the agents' training distribution. "
            "Cells: the test reward under the method's own training perturbation (RM1: `trained`; RM2: `trained-f2`) "
            "minus its clean test reward, paired by seed. MA and M3 trained clean; their column is `trained` (the "
            "same seed's RM1 state adversaries) minus clean, for contrast. A positive cell means the policy does "
            "better under that attack than without one.", "",
            "| scenario | team | " + " | ".join(LABELS.get(m, m) for m in methods) + " |",
            "|" + "---|" * (2 + len(methods)), *rows, "",
            "Better under its own perturbation than clean, with 95 % confidence: "
            + (", ".join(above) if above else "none") + ".", ""]


def _scenario_rank(scenario: str) -> int:
    """Sort key: the core scenarios in their table order, any other after them."""
    return CORE_SCENARIOS.index(scenario) if scenario in CORE_SCENARIOS else len(CORE_SCENARIOS)


def constant_shift_section(out: Path) -> list[str]:
    """The records of ``benchmarks/const_shift.py`` in the store's ``const_shift/`` folder (a later file's
    row replaces an earlier one of the same run): how state-dependent the trained state adversaries'
    b is, and each policy's reward under b and under its mean b̄, paired by seed."""
    runs: dict[tuple, dict] = {}
    for path in sorted((out / "const_shift").glob("*.json")):
        for r in json.loads(path.read_text())["rows"]:
            runs[(r["scenario"], r["method"], int(r["seed"]))] = r
    if not runs:
        return []
    cells: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    constant, worst_check = set(), 0.0
    order = ("rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg")
    for (scen, method, seed), r in sorted(runs.items(), key=lambda kv: (
            _scenario_rank(kv[0][0]), order.index(kv[0][1]) if kv[0][1] in order else len(order), kv[0][2])):
        owner = "rmaac-gaussian" if r["condition"] == "trained-f2" else "rmaac-linear"  # whose state adversaries
        for g, t in r["teams"].items():
            b = r["b"][g]
            c = cells[(scen, method, g)]
            c["sign"].append(b["sign_constancy"])
            c["spread"].append(b["spread_over_eps"])
            c["b"].append(t["under_b"] - t["clean"])
            c["mean_b"].append(t["under_mean_b"] - t["clean"])
            c["gap"].append(t["under_mean_b"] - t["under_b"])
            worst_check = max(worst_check, abs(t["under_b"] - t["store_row"]))
            if b["spread_over_eps"] < 0.01:
                constant.add((scen, LABELS[owner], seed, g))
    lines = ["### Is the trained perturbation a constant shift?", "",
             "`benchmarks/const_shift.py` (records in the store's `const_shift/`) reruns each run's test under the "
             "state adversaries it meets in the grid (RM1: its own, f1; RM2: its own, f2; MA: the same seed's RM1), "
             "recording every b, and again with each state adversary's b replaced by its mean b̄ over those states "
             "(per agent and coordinate; every group's at once). Sign constancy: the mean over coordinates of "
             "|mean sign of b| over states (1: one sign everywhere); spread: b's standard deviation over states / ε. "
             "Rewards are paired by seed (mean ± 95 % over seeds); where the interval of `b̄ − b` includes 0, the "
             "fixed part of the attack cannot be told apart from the whole attack at these seeds. The pass under b equals the store's row in "
             f"every record (largest difference {worst_check:.2g}).", "",
             "| scenario | method | team | seeds | sign constancy | spread / ε | under b − clean | under b̄ − clean "
             "| b̄ − b |", "|---|---|---|---|---|---|---|---|---|"]
    for (scen, method, g), c in cells.items():
        n = len(c["b"])
        lines.append(f"| {scen} | {LABELS.get(method, method)} | {g} | {n} | {sum(c['sign']) / n:.2f} | "
                     f"{sum(c['spread']) / n:.2f} | {_fmt(*interval(c['b']))} | {_fmt(*interval(c['mean_b']))} | "
                     f"{_fmt(*interval(c['gap']))} |")
    lines += ["", "Trained state adversaries whose b does not depend on the state at all (spread below 1 % of ε: "
              "one fixed vector in every state), by the run they belong to: "
              + (", ".join(f"{sc} {m} s{sd} (group {g})" for sc, m, sd, g in sorted(
                  constant, key=lambda c: (_scenario_rank(c[0]), c[1:])))
                 if constant else "none") + ".", ""]
    return lines


def _spread_and_loss(by: Mapping[tuple, Mapping[int, Mapping]], idx,
                     cells: Sequence[tuple[str, str]]) -> tuple[list[str], str | None]:
    """Across the runs of each scenario-team (every method and seed pooled): Spearman's rank correlation
    between a run's action spread and what the worst case takes from its clean reward (clean −
    worst-case, from the store's rows), with its two-sided p-value and the number of runs; and a
    summary clause counting the scenario-teams where it is positive with p < 0.05."""
    from scipy.stats import spearmanr

    lines = ["Across runs, does a smaller spread go with a smaller loss under the worst case? Spearman's ρ between "
             "each run's spread and its clean − worst-case reward (its team's rows), every method and seed of the "
             "scenario pooled. It is an association between runs, not an experiment; MA-noise (below) is the "
             "experiment.", "", "| scenario | team | runs | ρ | p |", "|---|---|---|---|---|"]
    tested: list[bool] = []
    for scen, g in cells:
        xs, ys = [], []
        for (s, team, m), seeds in by.items():
            if (s, team) != (scen, g):
                continue
            for seed, t in seeds.items():
                clean = idx.get((scen, m, "clean", g), {}).get(seed)
                worst = idx.get((scen, m, "worst-case", g), {}).get(seed)
                if clean is not None and worst is not None:
                    xs.append(float(t["spread"]))
                    ys.append(float(clean["mean_reward"]) - float(worst["mean_reward"]))
        if len(xs) > 3:
            rho, p = spearmanr(xs, ys)
            lines.append(f"| {scen} | {g} | {len(xs)} | {rho:.2f} | {p:.3f} |")
            tested.append(rho > 0 and p < 0.05)
    if not tested:
        return [], None
    return lines + [""], (f"across runs, a larger spread goes with a larger worst-case loss (Spearman, p < 0.05) in "
                          f"{sum(tested)} of {len(tested)} scenario-teams")


def sensitivity_section(out: Path, idx=None) -> tuple[list[str], str | None]:
    """``(lines, summary)`` from the records of ``benchmarks/sensitivity.py`` in the store's
    ``sensitivity/`` folder (a later file's row replaces an earlier one of the same run): how much each
    policy's action depends on its observation, and how far the MAD attack moves it, per team, mean ±
    95 % over seeds; ``summary`` counts the scenario-teams where RMAAC's is below MADDPG's. With the
    store's index ``idx``, also the rank correlation of spread and worst-case loss across runs."""
    runs: dict[tuple, dict] = {}
    for path in sorted((out / "sensitivity").glob("*.json")):
        for r in json.loads(path.read_text())["rows"]:
            runs[(r["scenario"], r["method"], int(r["seed"]))] = r
    if not runs:
        return [], None
    by: dict[tuple, dict[int, dict]] = defaultdict(dict)  # (scenario, team, method) -> seed -> metrics
    check = 0.0
    for (scen, method, seed), r in runs.items():
        for g, t in r["teams"].items():
            by[(scen, g, method)][seed] = t
            check = max(check, abs(t["clean_reward"] - t["store_row"]))
    methods = [m for m in METHOD_ORDER if any(k[2] == m for k in by)]
    cells = sorted({(k[0], k[1]) for k in by}, key=lambda c: (_scenario_rank(c[0]), c[1]))
    lines = ["### How much do the actions depend on the observation?", "",
             "`benchmarks/sensitivity.py` (records in the store's `sensitivity/`) replays each run's clean test (its "
             f"rewards equal the store's rows: largest difference {check:.2g}) and, on every true observation s of "
             "it, measures the deterministic action π(s) (tanh-squashed, in [-1, 1]; means over agents, states and "
             "coordinates): its spread (standard deviation over the visited states: how much the action depends "
             "on the state at all) and its change |π(s + b) − π(s)| under the grid's MAD attack b (10 PGD steps of "
             "0.25 ε maximising the change). Mean ± 95 % over seeds. A policy whose action does not depend on its "
             "observation cannot be moved by any state perturbation: a small spread buys robustness by ignoring the "
             "state, and the clean test rewards above show what that costs.", ""]
    summary = []
    for metric, title, name in (("spread", "Spread of π(s) over the visited states", "spread"),
                                ("mad_change", "Change of π(s) under the MAD attack", "change under MAD")):
        lines += [f"{title}:", "", "| scenario | team | " + " | ".join(LABELS.get(m, m) for m in methods) + " |",
                  "|" + "---|" * (2 + len(methods))]
        for scen, g in cells:
            row = []
            for m in methods:
                vals = [t[metric] for t in by.get((scen, g, m), {}).values()]
                row.append("–" if not vals else f"{_fmt(*interval(vals))} (n={len(vals)})")
            lines.append(f"| {scen} | {g} | " + " | ".join(row) + " |")
        lines += [""]
        for rm in (m for m in ("rmaac-linear", "rmaac-gaussian") if m in methods):
            below = above = 0
            for scen, g in cells:
                a, b = by.get((scen, g, rm), {}), by.get((scen, g, "maddpg"), {})
                diffs = [a[k][metric] - b[k][metric] for k in sorted(set(a) & set(b))]
                if len(diffs) > 1:
                    mean, half = interval(diffs)
                    sign = _sign({"mean": mean, "ci95": half})
                    below += sign == -1
                    above += sign == 1
            summary.append(f"{LABELS[rm]}'s {name} below MA's in {below} of {len(cells)} scenario-teams, "
                           f"above it in {above}")
    text = "With 95 % confidence, paired by seed: " + "; ".join(summary) + "."
    lines += [text, ""]
    if idx is not None:
        corr, clause = _spread_and_loss(by, idx, cells)
        lines += corr
        if clause:
            text = f"{text[:-1]}; {clause}."
    return lines, text


def investigations(out: Path) -> dict[str, dict[str, Any]]:
    """The store's ``investigations.json``: what was found when a learning-check finding was looked
    into, ``{"findings": [{"finding", "seeds", "conclusion", "record"}]}``, keyed by the finding's name as
    the report writes it (``"pp/RM1, team adversary"``). ``seeds`` lists the training seeds the
    investigation looked at, so that the report can tell which seeds of a finding have finished since.
    Hand-written; its numbers live in the record."""
    path = out / "investigations.json"
    if not path.exists():
        return {}
    entries = json.loads(path.read_text())["findings"]
    for e in entries:
        missing = {"finding", "seeds", "conclusion", "record"} - set(e)
        if missing:
            raise ValueError(f"{path}: an entry lacks {sorted(missing)}: {e}")
        if not (isinstance(e["seeds"], list) and e["seeds"]
                and all(isinstance(s, int) and not isinstance(s, bool) for s in e["seeds"])):
            raise ValueError(f"{path}: 'seeds' must be a non-empty list of training seeds: {e}")
    return {e["finding"]: e for e in entries}


def _seed_span(seeds: Iterable[int]) -> str:
    """``[0, 1, 2, 4]`` -> ``"0-2, 4"``."""
    runs: list[list[int]] = []
    for s in sorted(set(seeds)):
        if runs and s == runs[-1][-1] + 1:
            runs[-1].append(s)
        else:
            runs.append([s])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)


def stale_jobs(out: Path, grid_jobs: Iterable[Any], condition: str) -> list[Any]:
    """The grid's jobs of test ``condition`` whose finished record in the store was made for another job
    of the same id (other options, e.g. another best-response budget): the runner's skip test fails for
    them, so the next ``mgspa bench`` run redoes them."""
    from torchrl_mgspa.bench.runner import read_record

    return [j for j in grid_jobs if (j.condition or {}).get("name") == condition
            and (rec := read_record(out, j.id)) is not None and rec.get("job") != j.to_dict()]


def pending_jobs(out: Path, grid_jobs: Iterable[Any]) -> list[Any]:
    """The grid's jobs the next ``mgspa bench`` run would do: no finished record of exactly that job
    (the runner's skip test)."""
    from torchrl_mgspa.bench.runner import _load_done

    return [j for j in grid_jobs if _load_done(out, j) is None]


# ------------------------------------------------------------------------------------------------ figures
def _training_records(out: Path) -> list[dict[str, Any]]:
    recs = []
    for p in sorted((out / "jobs").glob("train__*.json")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if rec.get("status") == "ok" and rec.get("result", {}).get("curve"):
            recs.append(rec)
    return recs


def _all_agents_curve(scen: str, curve: Mapping[str, Any]) -> list[float]:
    teams = curve["team_reward"]
    counts = AGENTS.get(scen, {t: 1 for t in teams})
    n = sum(counts.get(t, 0) for t in teams) or 1
    length = min(len(v) for v in teams.values())
    return [sum(counts.get(t, 0) * teams[t][i] for t in teams) / n for i in range(length)]


def _figures(out: Path, rows, fig_dir: Path, *, study: Mapping[str, Any] | None = None) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    figs: dict[str, str] = {}
    trains = _training_records(out)
    scen = [s for s in CORE_SCENARIOS if any(r["job"]["scenario"] == s for r in trains)]
    if scen:
        # One colour per method in every panel (a panel lacking a method must not shift the others').
        variants = sorted({r["job"]["variant"] for r in trains}, key=lambda v: (v not in METHOD_ORDER,
                                                                             METHOD_ORDER.index(v) if v in METHOD_ORDER else 0, v))
        colour = {v: f"C{i % 10}" for i, v in enumerate(variants)}
        fig, axes = plt.subplots(1, len(scen), figsize=(3.4 * len(scen), 3.0), squeeze=False)
        for ax, s in zip(axes[0], scen):
            by_m: dict[str, list[list[float]]] = defaultdict(list)
            per = 100
            for r in trains:
                if r["job"]["scenario"] == s:
                    by_m[r["job"]["variant"]].append(_all_agents_curve(s, r["result"]["curve"]))
                    per = r["result"]["curve"]["episodes_per_point"]
            means = []
            for m in (v for v in variants if v in by_m):
                curves = by_m[m]
                k = min(len(c) for c in curves)
                xs = [(i + 0.5) * per for i in range(k)]
                stats = [interval([c[i] for c in curves]) for i in range(k)]
                mean = [x[0] for x in stats]
                means += mean
                ax.plot(xs, mean, label=f"{LABELS.get(m, m)} (n={len(curves)})", lw=1, color=colour[m])
                if len(curves) > 1:
                    ax.fill_between(xs, [a - (h or 0) for a, h in stats], [a + (h or 0) for a, h in stats], alpha=0.2,
                                    color=colour[m])
            # The axis follows the means: a two-seed interval (t = 12.7) would otherwise flatten every curve.
            lo, hi = min(means), max(means)
            pad = 0.15 * (hi - lo or 1.0)
            ax.set_ylim(lo - pad, hi + pad)
            ax.set_title(f"{s} (all agents)", fontsize=8)
            ax.set_xlabel("training episode", fontsize=7)
            ax.tick_params(labelsize=7)
            ax.legend(fontsize=6)
        axes[0][0].set_ylabel("episode reward (raw), mean ± 95% CI", fontsize=7)
        fig.tight_layout()
        path = fig_dir / "core_learning_curves.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        figs["learning curves"] = str(path)
        # State-adversary probes: mean |b|/ε and the share of signs flipped between probes.
        fig, axes = plt.subplots(2, len(scen), figsize=(3.4 * len(scen), 4.6), squeeze=False)
        for j, s in enumerate(scen):
            for r in trains:
                if r["job"]["scenario"] != s or not r["result"]["curve"].get("state_adversary"):
                    continue
                probes = r["result"]["curve"]["state_adversary"]
                xs = [p["episode"] for p in probes]
                ratio = [sum(g["mean_ratio"] for g in p["groups"].values()) / len(p["groups"]) for p in probes]
                flips = [(p["episode"], sum(g["sign_flip_share"] for g in p["groups"].values()) / len(p["groups"]))
                         for p in probes if all(g["sign_flip_share"] is not None for g in p["groups"].values())]
                color = {"rmaac-linear": "C0", "rmaac-gaussian": "C1"}.get(r["job"]["variant"].split("@")[0], "C2")
                axes[0][j].plot(xs, ratio, color=color, lw=0.8, alpha=0.7)
                axes[1][j].plot([f[0] for f in flips], [f[1] for f in flips], color=color, lw=0.8, alpha=0.7)
            axes[0][j].set_title(s, fontsize=8)
            axes[0][j].set_ylim(0, 1.02)
            axes[1][j].set_xlabel("training episode", fontsize=7)
            for a in axes[:, j]:
                a.tick_params(labelsize=7)
        axes[0][0].set_ylabel("mean |b| / ε", fontsize=7)
        axes[1][0].set_ylabel("share of b's signs flipped", fontsize=7)
        fig.suptitle("state adversaries on the probe set\n(a line per run: blue RM1, orange RM2, green others)",
                     fontsize=8)
        fig.tight_layout()
        path = fig_dir / "core_state_adversaries.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        figs["state adversaries"] = str(path)
    # The best response's training: each run's (per group, where kept) return per round, relative to
    # its last rounds, one panel per scenario.
    curves = _br_curves([r for r in rows if r["condition"] == "best-response"])
    if curves:
        scens = [s for s in CORE_SCENARIOS if any(c[0] == s for c in curves)]
        scens += sorted({c[0] for c in curves} - set(scens))
        fig, axes = plt.subplots(1, len(scens), figsize=(2.6 * len(scens), 2.8), squeeze=False)
        per = next((r.get("br_episodes_per_round") for r in rows if r.get("br_episodes_per_round")), None) or 10
        team_colors: dict[str, str] = {}
        for ax, scen in zip(axes[0], scens):
            for _, team, _, ret in (c for c in curves if c[0] == scen):
                color = team_colors.setdefault(team, f"C{len(team_colors)}")
                last = sum(ret[-5:]) / len(ret[-5:])
                ax.plot([(i + 1) * per for i in range(len(ret))], [x - last for x in ret], lw=0.5, alpha=0.5,
                        color=color)
            ax.axhline(0, color="k", lw=0.5)
            ax.set_title(scen, fontsize=8)
            ax.set_xlabel("training episodes", fontsize=7)
            ax.tick_params(labelsize=6)
        axes[0][0].set_ylabel("return − its last 5 rounds' mean", fontsize=7)
        axes[0][-1].legend(handles=[plt.Line2D([], [], color=c, label=t) for t, c in team_colors.items()],
                           fontsize=6, title="attacked team", title_fontsize=6)
        fig.suptitle(f"best-response state adversaries' training ({len(curves)} curves)", fontsize=8)
        fig.tight_layout()
        path = fig_dir / "core_best_response.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        figs["best response"] = str(path)
    # The attacked test reward against the best response's budget (``budget_study``): a plateau is
    # where a line goes flat.
    if study is not None:
        fig, ax = plt.subplots(figsize=(7.0, 3.2))
        cmap = plt.get_cmap("tab20")
        for i, ((scen, run, team), by) in enumerate(sorted(study["runs"].items())):
            if len(by) < 2:
                continue
            bs = sorted(by)
            ax.plot(bs, [by[b] for b in bs], marker="o", ms=3, lw=1, color=cmap(i % 20),
                    label=f"{scen} {run} ({team})")
        ax.set_xscale("log")
        ax.set_xlabel("best-response training budget (episodes)", fontsize=7)
        ax.set_ylabel("attacked test reward (400 episodes)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5, loc="center left", bbox_to_anchor=(1.01, 0.5))
        fig.suptitle("the best response trained longer: the store's br_budget/ records", fontsize=8)
        fig.tight_layout()
        path = fig_dir / "core_br_budget.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        figs["best-response budget"] = str(path)
    return figs


# ------------------------------------------------------------------------------------------------ report
def _br_rule(brs: Sequence[Mapping[str, Any]]) -> str:
    """The best responses' stopping rule, in words, from the options their records hold."""
    rules = set()
    for r in brs:
        o = r.get("br_options") or {}
        if not o:
            continue
        per, budget, minr = o["episodes_per_round"], o["max_episodes"], o["min_rounds"]
        if minr * per >= budget:
            rules.add(f"a fixed budget of {budget:,} episodes, {per} per round")
        else:
            rules.add(f"plateau rule: the mean adversary return of the last {o['window']} rounds of {per} episodes "
                      f"improved by less than {o['tol']:.0%} on the {o['window']} before, after at least {minr} "
                      f"rounds; budget {budget:,} episodes")
    return "; ".join(sorted(rules)) or "options not recorded"


def _br_curves(brs: Sequence[Mapping[str, Any]]) -> list[tuple[str, str, int | None, list[float]]]:
    """``(scenario, team, budget, per-round returns)`` of each best-response run's state adversaries:
    one curve per group where the record keeps them per group (``br_group_returns``), else the one curve
    of all groups together: in a one-team scenario that is the team's curve, else team
    ``"all teams (sum)"``. ``budget`` is the run's ``max_episodes`` (None where not recorded)."""
    teams: dict[tuple, set[str]] = defaultdict(set)
    for r in brs:
        if r.get("team") not in (None, "all"):
            teams[(r["scenario"], r["method"], r["seed"])].add(r["team"])
    curves = []
    for key, r in {(r["scenario"], r["method"], r["seed"]): r for r in brs}.items():
        budget = (r.get("br_options") or {}).get("max_episodes")
        per_group = r.get("br_group_returns") or {}
        if per_group:
            curves += [(r["scenario"], g, budget, list(ret)) for g, ret in sorted(per_group.items())]
        elif r.get("br_returns"):
            only = teams[key] if len(teams[key]) == 1 else {"all teams (sum)"}
            curves.append((r["scenario"], next(iter(only)), budget, list(r["br_returns"])))
    return curves


def _late_gain(brs: Sequence[Mapping[str, Any]], k: int = 20) -> dict[str, Any] | None:
    """Over the best-response curves (:func:`_br_curves`) with at least 3k rounds: mean and 95 %
    half-width of (last k rounds − the k before) and of (last k − first k) of the state adversaries'
    per-round return, over all curves and per ``(scenario, team, budget)`` (``"by"``): a curve of a
    smaller budget says nothing of the plateau at a larger one."""
    late, total = defaultdict(list), defaultdict(list)
    for scen, team, budget, ret in _br_curves(brs):
        if len(ret) < 3 * k:
            continue
        last, before, first = (sum(x) / k for x in (ret[-k:], ret[-2 * k:-k], ret[:k]))
        for key in (None, (scen, team, budget)):
            late[key].append(last - before)
            total[key].append(last - first)
    if not late:
        return None

    def stats(key):
        m, h = interval(late[key])
        mt, ht = interval(total[key])
        return {"n": len(late[key]), "mean": m, "ci95": h, "total": mt, "total_ci95": ht}

    return {**stats(None), "by": {key: stats(key) for key in sorted(late, key=str) if key is not None}}


def budget_study(out: Path) -> dict[str, Any] | None:
    """The best response's attacked test reward against its training budget, from the records of
    ``benchmarks/br_budget.py`` kept in the store's ``br_budget/`` folder (none: None).

    Returns ``{"budgets", "runs": {(scenario, run, team): {budget: reward}}, "prey", "gains"}``:
    ``prey`` = ``{(scenario, run): {budget: split}}`` for the rows that split pp's attacked prey reward
    into simple_tag's boundary penalty and the rest (``docs/records/2026-12-24/br_long/br_long.py``); per step
    (from the smallest budget to each larger one, and from the second largest to the largest), the
    mean and 95 % half-width over the (run, team) pairs that have both budgets of the reward at the
    larger minus that at the smaller, and the lowest such difference (``min``). Negative with an
    interval that excludes 0 means the longer-trained attack hurts more (no plateau yet).
    """
    runs: dict[tuple[str, str, str], dict[int, float]] = defaultdict(dict)
    prey: dict[tuple[str, str], dict[int, dict[str, float]]] = defaultdict(dict)
    for p in sorted((out / "br_budget").glob("*.json")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        for r in rec.get("rows", []):
            if r.get("budget") is None or r.get("stopped") != "budget":
                continue  # the plateau rule's rows have no fixed budget
            scen, run = Path(r["run"]).parts[-2:]
            for team, reward in r["teams"].items():
                runs[(scen, run, team)][int(r["budget"])] = float(reward)
            if "prey" in r:
                prey[(scen, run)][int(r["budget"])] = r["prey"]
    if not runs:
        return None
    budgets = sorted({b for v in runs.values() for b in v})
    # From the smallest budget to each larger one, and from the second largest to the largest (is
    # the largest budget itself a plateau?).
    steps = [(budgets[0], b) for b in budgets[1:]]
    if len(budgets) >= 3:
        steps.append((budgets[-2], budgets[-1]))
    gains = []
    for lo, hi in steps:
        diffs = {k: v[hi] - v[lo] for k, v in runs.items() if lo in v and hi in v}
        if diffs:
            m, h = interval(list(diffs.values()))
            low = min(diffs, key=diffs.get)
            gains.append({"n": len(diffs), "mean": m, "ci95": h, "min": diffs[low], "min_at": low, "from": lo,
                          "to": hi})
    return {"budgets": budgets, "runs": dict(runs), "prey": dict(prey), "gains": gains}


def _job_kind(kind: str, variant: str | None, condition: Mapping[str, Any] | None,
              attack_options: Mapping[str, Any] | None) -> str:
    """The cost table's kind of a job (of its record's ``job`` dict or a grid job's fields): a
    best-response test is priced by its budget, which sets most of its cost."""
    if kind == "train":
        return f"train {variant.split('@')[0]}" + ("@h" if "@" in variant else "")
    if kind == "ref":
        return "ref"
    name = condition["name"]
    budget = (attack_options or {}).get("max_episodes")
    return f"eval {name} ({budget:,} episodes)" if name == "best-response" and budget else f"eval {name}"


def _costs(out: Path) -> tuple[dict[tuple[str, str], list[float]], int]:
    """``(costs, n_cpu)``: the seconds of the store's finished jobs per ``(job kind, scenario)``, and how many
    of them are CPU time. A record's own CPU time (``cpu_s``, kept from 5e2aa04 on) is used where it has one:
    unlike its wall time, neither a paused grid nor a process beside it inflates it."""
    costs: dict[tuple[str, str], list[float]] = defaultdict(list)
    n_cpu = 0
    for p in (out / "jobs").glob("*.json"):
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if rec.get("status") != "ok":
            continue
        job = rec["job"]
        kind = _job_kind(job["kind"], job.get("variant"), job.get("condition"), job.get("attack_options"))
        if rec.get("cpu_s") is not None:
            n_cpu += 1
            costs[(kind, job["scenario"])].append(float(rec["cpu_s"]))
        else:
            costs[(kind, job["scenario"])].append(float(rec.get("wall_s") or 0))
    return costs, n_cpu


def _by_kind(costs: Mapping[tuple[str, str], Sequence[float]]) -> dict[str, list[float]]:
    """The seconds of :func:`_costs` per job kind, every scenario together."""
    by_kind: dict[str, list[float]] = defaultdict(list)
    for (k, _), v in costs.items():
        by_kind[k] += list(v)
    return by_kind


_BR_KIND = re.compile(r"eval best-response \(([\d,]+) episodes\)")  # _job_kind's name of a budget


def price_grid(costs: Mapping[tuple[str, str], Sequence[float]], jobs: Iterable[tuple[str, str]]) -> tuple[float, int]:
    """``(seconds, jobs left out)`` of ``jobs`` (``(kind, scenario)`` each), each priced at the mean of
    its kind in its scenario (scenarios differ several-fold in cost), else of its kind anywhere, else
    (an ablation's training not run yet) of RM1's training in that scenario or anywhere, else (a
    best-response budget not run yet) the largest measured budget's mean in that scenario or anywhere,
    scaled by the ratio of budgets (its rounds have a fixed size, so its cost grows with the episodes)."""
    def mean(xs):
        return sum(xs) / len(xs)

    def budget(kind: str) -> int | None:
        m = _BR_KIND.fullmatch(kind)
        return int(m[1].replace(",", "")) if m else None

    by_kind = _by_kind(costs)
    est, unknown = 0.0, 0
    for kind, scen in jobs:
        for k in (kind, "train rmaac-linear") if kind.startswith("train ") else (kind,):
            if costs.get((k, scen)):
                est += mean(costs[(k, scen)])
                break
            if by_kind.get(k):
                est += mean(by_kind[k])
                break
        else:
            n = budget(kind)
            pools = ({k: v for (k, sc), v in costs.items() if sc == scen}, by_kind) if n else ()
            for pool in pools:
                measured = [(b, v) for k, v in pool.items() if v and (b := budget(k))]
                if measured:
                    b, v = max(measured)
                    est += mean(v) * n / b
                    break
            else:
                unknown += 1
    return est, unknown


class Finding(NamedTuple):
    """A learning-check finding: its name as ``investigations.json`` keys it, what the store shows, and the
    training seeds of the comparison it rests on (none where a reference or test is missing: that wants a
    job, not an investigation)."""

    name: str
    what: str
    seeds: list[int]


def _learning_cell(idx, s: str, m: str, cond: str, team: str, ref: str, flags: list[Finding]) -> str:
    """One cell of a learning check: method ``m``'s reward under ``cond`` (``clean``; in a team game
    ``vs-untrained``, team by team) with its paired difference to the reference ``ref`` tested clean. Appends
    a finding to ``flags`` where it does not beat the reference with 95 % confidence, where the reference
    of its seeds is missing, or where a team game's ``vs-untrained`` test has not run yet."""
    team_game = cond == "vs-untrained"
    mean, half, n = _cell(idx, s, m, cond, team)
    d = paired_difference(idx, s, m, ref, cond, team, cond_b="clean")
    name = f"{s}/{LABELS.get(m, m)}" + (f", team {team}" if team_game else "")
    if d is not None and _sign(d) != 1:
        flags.append(Finding(name, f"{cond} − {ref} = {_not_above(d)}{_by_seed(idx, s, m, ref, cond, team)}",
                             d["seeds"]))
    elif mean is not None and d is None:
        flags.append(Finding(name, f"no {ref} reference of the same seed", []))
    elif mean is None and team_game and _cell(idx, s, m, "clean", team)[0] is not None:
        flags.append(Finding(name, "trained, but its vs-untrained test has not run yet", []))
    tag = "" if d is None else f"; Δ {ref} {_fmt(d['mean'], d['ci95'])}"
    return "–" if mean is None else f"{_fmt(mean, half)} (n={n}{tag})"


def untrained_reference(method: str) -> str:
    """The reference a method's learning check pairs it with: the untrained networks of its own input size
    (``untrained@h<h>`` for a history run ``…@h<h>``; Markov networks cannot read a history)."""
    return f"untrained@h{method.split('@h')[1]}" if "@h" in method else "untrained"


def ablation_learning_section(idx, scenarios: Sequence[str], flags: list[Finding]) -> list[str]:
    """The learning check of the ablations (RM1-qsa, MA-noise, RM1 with history h), as the core methods': the clean
    test, in a team game each team against untrained opponents. A history run is compared with the untrained
    networks of its own input size (reference ``untrained@h<h>``): Markov networks cannot read a history.
    Appends its findings to ``flags``."""
    abl = [m for m in METHOD_ORDER if m in ABLATIONS and any(k[1] == m for k in idx)]
    abl += sorted({k[1] for k in idx if k[1].startswith("rmaac-linear@h")} - set(abl))
    if not abl:
        return []
    L = ["Ablations: the same check, each against the untrained networks of its own input size (a history run "
         "against `untrained@h<h>`); in a team game each team against those untrained networks (`vs-untrained`).", "",
         "| scenario | team | " + " | ".join(LABELS.get(m, m) for m in abl) + " |", "|" + "---|" * (2 + len(abl))]
    for s in scenarios:
        team_game = s in TEAM_GAMES
        cond = "vs-untrained" if team_game else "clean"
        for team in sorted(AGENTS.get(s, {})) if team_game else ["all"]:
            cells = [_learning_cell(idx, s, m, cond, team, untrained_reference(m), flags) for m in abl]
            if any(c != "–" for c in cells):
                L.append(f"| {s} | {team} | " + " | ".join(cells) + " |")
    return L + [""]


def learning_section(out: Path, idx, scen: Sequence[str], methods: Sequence[str],
                     rel: Mapping[str, str]) -> tuple[list[str], str]:
    """"Do the methods learn?": each method's clean test beside the references, per team in a team game,
    the ablations, the findings (with what investigating them found), the learning curves, and how the
    policies fare under their own training perturbation. Returns the lines and the summary's line: how many
    findings, and which of their seeds no investigation has looked at yet."""
    flags: list[Finding] = []
    L = ["## Do the methods learn? Clean test reward beside the references", "",
          "References, tested clean on the same test seeds: `untrained` (the networks a run of that seed starts from), "
          "`random-actions` (uniform in the action box) and, on cn, `go-to-landmark` (a hand-written controller, "
          "agent i to landmark i). Δ untrained = paired difference to the untrained networks of the same seed.", ""]
    L += ["| scenario | " + " | ".join(LABELS.get(m, m) for m in methods) + " | untrained | random-actions | go-to-landmark |",
          "|" + "---|" * (4 + len(methods))]
    for s in scen:
        cells = []
        for m in methods:
            mean, half, n = _cell(idx, s, m, "clean")
            d = paired_difference(idx, s, m, "untrained", "clean")
            tag = "" if d is None else f"; Δ untrained {_fmt(d['mean'], d['ci95'])}"
            cells.append("–" if mean is None else f"{_fmt(mean, half)} (n={n}{tag})")
            if d is not None and _sign(d) != 1 and s not in TEAM_GAMES:
                own = paired_difference(idx, s, m, "untrained", OWN_ATTACK[m], cond_b="clean") \
                    if m.startswith("rmaac") else None
                tail = "" if own is None else (f"; under its own training perturbation (`{OWN_ATTACK[m]}`) − "
                                               f"untrained clean = {_fmt(own['mean'], own['ci95'])} (n={own['n']})")
                flags.append(Finding(f"{s}/{LABELS.get(m, m)}",
                                     f"clean − untrained = {_not_above(d)}{_by_seed(idx, s, m, 'untrained', 'clean')}"
                                     f"{tail}", d["seeds"]))
        refs = [_cell(idx, s, r, "clean") for r in ("untrained", "random-actions", "go-to-landmark")]
        cells += [_fmt(c[0], c[1]) + (f" (n={c[2]})" if c[0] is not None else "") if c[0] is not None else "–" for c in refs]
        L.append(f"| {s} | " + " | ".join(cells) + " |")
    L += [""]
    team_scen = [s for s in scen if s in TEAM_GAMES]
    if team_scen:
        L += ["**Team games** (" + ", ".join(team_scen) + "). Both teams of a clean test are trained, and each learns "
              "against the other, so a team's clean reward, and the `all` mean above, can fall below the untrained "
              "networks' while both teams learn. The learning check of a team game is therefore per team: "
              "`vs-untrained` plays the run's trained team against the untrained networks of the same seed on "
              "the other side, and Δ untrained is its paired difference to the untrained networks playing both "
              "sides (the `untrained` reference of that team). Teams are MPE's groups: `adversary` is MPE's own adversary "
              "team (in pd the agent that is not told which landmark is the target), not a state adversary.", ""]
        L += ["| scenario | team | " + " | ".join(LABELS.get(m, m) for m in methods) + " | untrained |",
              "|" + "---|" * (3 + len(methods))]
        for s in team_scen:
            for team in sorted(AGENTS.get(s, {})):
                cells = [_learning_cell(idx, s, m, "vs-untrained", team, "untrained", flags) for m in methods]
                ref = _cell(idx, s, "untrained", "clean", team)
                cells.append("–" if ref[0] is None else f"{_fmt(ref[0], ref[1])} (n={ref[2]})")
                L.append(f"| {s} | {team} | " + " | ".join(cells) + " |")
        L += [""]
    L += ablation_learning_section(idx, scen, flags)
    looked_into = investigations(out)
    open_ = []  # the findings with seeds that no investigation has looked at, for the summary
    if flags:
        L += ["Findings (a method whose clean reward, in a team game each team's reward against untrained "
              "opponents, does not beat the untrained networks with 95 % confidence):", ""]
        for f in flags:
            e = looked_into.get(f.name)
            line = f"- {f.name}: {f.what}"
            new = sorted(set(f.seeds) - set(() if e is None else e["seeds"]))
            if e is not None:
                line += f". Investigated (seeds {_seed_span(e['seeds'])}): {e['conclusion']} (`{e['record']}`)"
                if new:
                    line += f"; seed(s) {_seed_span(new)} finished since and not investigated yet"
            if new:
                open_.append(f"{f.name} (seeds {_seed_span(new)})")
            L.append(line)
        L += [""]
    if "learning curves" in rel:
        L += ["Training curves: the mean episode reward of all agents per 100 training episodes, mean ± 95 % interval "
              "over seeds. RMAAC trains under its own state adversaries (its curve is an attacked reward), the ablation "
              "MA-noise under s + N(0, I), MADDPG and M3DDPG on clean observations. Each axis spans the means (a band of two seeds can reach past it). In a team "
              "game the all-agents curve mixes two teams that learn against each other (see the per-team check "
              "above).", "", f"![learning curves]({rel['learning curves']})", ""]
    L += own_attack_section(idx, scen, methods)
    L += constant_shift_section(out)
    summary = (f"- Learning check: {len(flags)} finding(s) (listed under \"Do the methods learn?\"); "
               + (f"not yet investigated: {'; '.join(open_)}." if open_ else "every one investigated in all its seeds."))
    return L, summary


def claims_section(idx, scen: Sequence[str], methods: Sequence[str]) -> tuple[list[str], list[str]]:
    """One verdict per claim of the paper (fig_test_mean's four conditions, tab_test_var, tab_hisotry),
    with its table and paired differences; returns the lines and the summary's line of each."""
    L, summary = ["## The paper's claims, one verdict each", ""], []
    for cid, text, rm, cond, claimed in CLAIMS:
        L += [f"### {cid}", "", f"Paper: {text}", ""]
        L += _table(idx, scen, methods, [cond])
        L += [""]
        signs: dict[str, list[int | None]] = {}
        ev = []
        for s in scen:
            ds = [paired_difference(idx, s, rm, b, cond) for b in BASELINES]
            signs[s] = [_sign(d) for d in ds]
            ev.append(f"{s}: {LABELS[rm]} − MA {_fmt(ds[0]['mean'], ds[0]['ci95']) if ds[0] else '–'}, "
                      f"{LABELS[rm]} − M3 {_fmt(ds[1]['mean'], ds[1]['ci95']) if ds[1] else '–'}")
        v = verdict(signs, claimed)
        summary.append(f"- {cid}: **{v}**.")
        L += [f"**Verdict: {v}.** Paired differences (all agents): " + "; ".join(ev) + ".", ""]
    # variance
    L += ["### tab_test_var", "", "Paper: RMAAC's test rewards have the lowest variance under the optimal perturbation "
          "in most scenarios. Cells: mean over seeds of the variance of the 400 test episodes (per team; `all` has no "
          "episode-level variance here).", ""]
    teams = sorted({k[3] for k in idx if k[3] != "all"})
    for team in teams:
        L += [f"Team `{team}`:", ""] + _table(idx, scen, methods, ["trained", "trained-f2"], team, "var_reward") + [""]
    low = []
    for s in scen:
        for team in [t for t in teams if (s, "rmaac-linear", "trained", t) in idx]:
            ds = [paired_difference(idx, s, b, "rmaac-linear", "trained", team, what="var_reward") for b in BASELINES]
            sg = [_sign(d) for d in ds]
            low.append((s, team, sg))
    sup = sum(1 for _, _, sg in low if all(x == 1 for x in sg))
    con = sum(1 for _, _, sg in low if -1 in sg)
    und = sum(1 for _, _, sg in low if None in sg)
    L += [f"**Verdict:** RM1's variance under `trained` is below both baselines' with 95 % confidence in {sup} of "
          f"{len(low)} scenario-teams, above some baseline's in {con}, undecided (one seed) in {und}.", ""]
    summary.append(f"- tab_test_var: RM1's variance under `trained` lowest with 95 % confidence in {sup} of {len(low)} "
                   f"scenario-teams, above some baseline's in {con}, one seed in {und}.")
    # history
    L += ["### tab_hisotry", "", "Paper: history-dependent RM1 (h = 4) beats Markov RM1 in all five scenarios "
          "(each under its own state adversaries).", ""]
    hist = [m for m in sorted({k[1] for k in idx}) if m.startswith("rmaac-linear@h")]  # not their references
    if hist:
        L += _table(idx, scen, ["rmaac-linear", *hist], ["clean", "trained"]) + [""]
        diffs = {s: {c: paired_difference(idx, s, hist[0], "rmaac-linear", c) for c in ("trained", "clean")}
                 for s in scen}
        signs = {s: [_sign(diffs[s]["trained"])] for s in scen if (s, hist[0], "trained", "all") in idx}
        v = verdict(signs, CORE_SCENARIOS) if len(signs) == 5 else "undecided (not run yet in every scenario)"
        ev = []
        for s, ds in diffs.items():
            if any(ds.values()):
                ev.append(f"{s}: " + ", ".join(
                    f"{c} {_fmt(d['mean'], d['ci95'])} (n={d['n']})" for c, d in ds.items() if d))
        L += [f"**Verdict: {v}.**" + (f" Paired differences {LABELS.get(hist[0], hist[0])} − RM1 (all agents; "
                                      "the verdict reads `trained`): " + "; ".join(ev) + "." if ev else ""), ""]
    else:
        v = "undecided (the h = 4 runs come after seeds 0-2 of every core cell and have not run yet)"
        L += ["**Verdict: undecided** — the h = 4 runs come after seeds 0-2 of every core cell and have not run yet.", ""]
    summary.append(f"- tab_hisotry: **{v}**.")
    return L, summary


def worst_case_section(out: Path, idx, rows, base_rows, scen: Sequence[str], methods: Sequence[str],
                       pending: Sequence[Any], study: Mapping[str, Any] | None,
                       rel: Mapping[str, str]) -> tuple[list[str], str | None]:
    """The worst case (the lowest of best response, critic and MAD attacks): its table, the ranking beside
    the paper's with paired differences, which attack was worst, and whether the best response's budget
    reached a plateau. Returns the lines and the summary's line (None before any worst-case row)."""
    L = ["## Worst case: the lowest of best response, critic and MAD attacks", ""]
    L += _table(idx, scen, methods + [m for m in ABLATIONS if any(k[1] == m for k in idx)],
                ["trained", "worst-case"]) + [""]
    L += ["Ranking by mean worst-case reward (all agents), beside the paper's ranking under its optimal perturbation "
          "(RMAAC first in every scenario but keep-away under f1):", ""]
    lines, worst_ranks, worst_above, worst_below = _rank_and_pair(idx, scen, methods, "worst-case")
    L += lines
    # The critic attack descends each run's own critic, so a difference under it is partly one between
    # the critics; the best response and MAD attack the policy alone.
    lines, policy_ranks, policy_above, policy_below = _rank_and_pair(idx, scen, methods, "worst-policy")
    if policy_ranks:
        L += ["", "Without the critic attack, which descends each run's own critic (so that a difference under it is "
              "partly one between the methods' critics): `worst-policy` = the lowest of the best response and MAD, "
              "which attack the policy alone. Ranking by mean:", ""] + lines
    attacks = defaultdict(int)
    for r in rows:
        if r["condition"] == "worst-case" and r["team"] == "all":
            attacks[r.get("worst_attack")] += 1
    if attacks:
        L += ["", "Which attack was the worst (all agents, per run): " + ", ".join(f"{k} {v}" for k, v in attacks.items())]
    brs = [r for r in base_rows if r["condition"] == "best-response"]
    stops = defaultdict(int)
    for r in {(r["scenario"], r["method"], r["seed"]): r for r in brs}.values():
        stops[r.get("br_stopped")] += 1
    if stops:
        L += ["", "Best response's budget: " + ", ".join(f"stopped by {k}: {v}" for k, v in stops.items())
              + " (" + _br_rule(brs) + ")."]
        stale = stale_jobs(out, pending, "best-response")  # a stale job is a pending one
        if stale:
            by_budget: dict[int, set[str]] = defaultdict(set)
            for j in stale:
                if (j.attack_options or {}).get("max_episodes"):
                    by_budget[j.attack_options["max_episodes"]].add(j.scenario)
            now = "; ".join(f"{b:,} episodes in {', '.join(sorted(sc, key=_scenario_rank))}"
                            for b, sc in sorted(by_budget.items()))
            L += ["", f"**{len(stale)} of these best-response rows were made with other options than the grid's "
                  "current ones**" + (f" (its budget is now {now})" if now else "")
                  + ": the next `mgspa bench` run redoes them, and the worst-case rows above change with them."]
        late = _late_gain(brs)
        if late is not None:
            L += ["", "Is the budget enough? The state adversaries' return (minus their team's reward, per episode, "
                  "with their exploration noise) averaged over the last 20 training rounds, minus the same over "
                  f"the 20 rounds before: over all {late['n']} curves {_fmt(late['mean'], late['ci95'])} (first 20 "
                  f"rounds to last 20: {_fmt(late['total'], late['total_ci95'])}). A late gain whose interval "
                  "lies above 0 means the attack had not plateaued. Per scenario and attacked team (one curve per "
                  "best-response run; `all teams (sum)` where a record keeps only the sum over teams, which in "
                  "a team game partly cancels):", "",
                  "| scenario | team | budget (episodes) | curves | last 20 − 20 before | last 20 − first 20 |",
                  "|---|---|---|---|---|---|"]
            for (sc, team, budget), g in late["by"].items():
                L.append(f"| {sc} | {team} | {f'{budget:,}' if budget else '–'} | {g['n']} | "
                         f"{_fmt(g['mean'], g['ci95'])} | {_fmt(g['total'], g['total_ci95'])} |")
            rising = [f"{sc}/{team} at {budget:,}" if budget else f"{sc}/{team}"
                      for (sc, team, budget), g in late["by"].items()
                      if g["ci95"] is not None and g["mean"] - g["ci95"] > 0]
            L += ["", "Still rising at the end of the budget, with 95 % confidence: "
                  + (", ".join(rising) if rising else "none") + "."]
        if study is not None:
            bs = study["budgets"]
            L += ["", "The same attack trained longer (`benchmarks/br_budget.py`, a fixed budget each, the grid's "
                  "test episodes and seeds; records in the store's `br_budget/`): the attacked test reward per team.",
                  "", "| scenario | run | team | " + " | ".join(f"{b:,} episodes" for b in bs) + " |",
                  "|---|---|---|" + "---|" * len(bs)]
            for (sc, run, team), v in sorted(study["runs"].items()):
                L.append(f"| {sc} | {run} | {team} | " + " | ".join(f"{v[b]:.2f}" if b in v else "–" for b in bs)
                         + " |")
            for gain in study["gains"]:
                plateau = ("the mean drop excludes 0 at 95 %: no plateau at the smaller budget"
                           if gain["ci95"] is not None and gain["mean"] + gain["ci95"] < 0 else
                           "the mean's 95 % interval includes 0" if gain["ci95"] is not None else "one pair, no interval")
                sc, run, team = gain["min_at"]
                L += ["", f"Reward at {gain['to']:,} minus at {gain['from']:,} episodes, over {gain['n']} run-teams: "
                      f"mean {_fmt(gain['mean'], gain['ci95'])} ({plateau}); lowest {gain['min']:.2f} "
                      f"({sc} {run}, team {team}). A large drop in one run-team means that run had not "
                      "plateaued at the smaller budget, whatever the mean."]
            if study["prey"]:
                L += ["", "pp's prey under these attacks: its reward split into simple_tag's "
                      "boundary penalty, from the prey's true position (at most 10 per coordinate and step, so "
                      "at least -500 an episode), and the rest (collisions with the predators), with the share of "
                      "steps the prey spends outside the [-1, 1] box.", "",
                      "| run | budget (episodes) | prey reward | boundary penalty | rest | steps outside the box |",
                      "|---|---|---|---|---|---|"]
                for (sc, run), by in sorted(study["prey"].items()):
                    for b, sp in sorted(by.items()):
                        reward = sp["boundary_penalty"] + sp["rest"]
                        L.append(f"| {sc} {run} | {b:,} | {reward:.2f} | {sp['boundary_penalty']:.2f} | "
                                 f"{sp['rest']:.2f} | {100 * sp['share_of_steps_outside_box']:.1f} % |")
        if "best response" in rel:
            L += ["", f"![best response]({rel['best response']})"]
        if "best-response budget" in rel:
            L += ["", f"![best-response budget]({rel['best-response budget']})"]
    L += [""]
    if not worst_ranks:
        return L, None
    line = ("- Worst case (the lowest of three attacks), RMAAC's place by mean reward, all agents (means "
            "only; the section gives the intervals): " + "; ".join(worst_ranks) + ". Above both baselines "
            "with 95 % confidence, paired by seed: " + (", ".join(worst_above) or "none")
            + "; below one of them: " + (", ".join(worst_below) or "none") + ".")
    if policy_ranks:
        line += (" Without the critic attack (best response and MAD only): " + "; ".join(policy_ranks)
                 + "; above both baselines: " + (", ".join(policy_above) or "none") + "; below one of them: "
                 + (", ".join(policy_below) or "none") + ".")
    return L, line


def _rank_and_pair(idx, scen: Sequence[str], methods: Sequence[str], cond: str):
    """``(lines, ranks, above, below)`` under ``cond``: the methods ranked by mean reward (all agents) per
    scenario, RM1's and RM2's paired differences to each baseline, and the scenario/method cells above both
    baselines or below one of them with 95 % confidence."""
    L: list[str] = []
    ranks: list[str] = []
    above: list[str] = []
    below: list[str] = []
    for s in scen:
        means = ((_cell(idx, s, m, cond)[0], m) for m in methods)
        ranked = sorted(((v, m) for v, m in means if v is not None), reverse=True)
        if ranked:
            L.append(f"- {s}: " + " > ".join(f"{LABELS.get(m, m)} ({v:.2f})" for v, m in ranked))
            ranks.append(f"{s} " + ", ".join(f"{LABELS[m]} {i + 1}" for i, (_, m) in enumerate(ranked)
                                             if m.startswith("rmaac")) + f" of {len(ranked)}")
    # The ranking is by means; the paired differences say which places the seeds can tell apart.
    paired = []
    for s in scen:
        ds = [(f"{LABELS[rm]} − {LABELS[b]}", paired_difference(idx, s, rm, b, cond))
              for rm in ("rmaac-linear", "rmaac-gaussian") for b in BASELINES]
        if any(d for _, d in ds):
            paired.append(f"{s}: " + ", ".join(f"{name} {_fmt(d['mean'], d['ci95'])}" for name, d in ds if d))
            for rm in ("rmaac-linear", "rmaac-gaussian"):
                sg = [_sign(d) for name, d in ds if name.startswith(LABELS[rm] + " ")]
                if sg and all(x == 1 for x in sg):
                    above.append(f"{s}/{LABELS[rm]}")
                elif -1 in sg:
                    below.append(f"{s}/{LABELS[rm]}")
    if paired:
        L += ["", f"Paired differences under `{cond}` (all agents, by seed): " + "; ".join(paired) + ".", "",
              "RMAAC above both baselines with 95 % confidence: " + (", ".join(above) or "none")
              + "; below one of them: " + (", ".join(below) or "none") + "."]
    return L, ranks, above, below


class AdversaryProbe(NamedTuple):
    """One RMAAC run's state adversaries over training, each figure the mean over the run's groups."""

    scenario: str
    variant: str
    seed: int
    first_ratio: float  # mean |b|/ε at the first probe (before the first update round)
    last_ratio: float  # mean |b|/ε at the end
    saturated: float  # share of features with |b|/ε > 0.95 at the end
    sign_flips: float  # mean share of b's signs flipped between consecutive probes, over the last ten


def adversary_probes(out: Path) -> list[AdversaryProbe]:
    """The state-adversary probes of every RMAAC training record of the store."""
    def group_mean(probe: Mapping[str, Any], key: str) -> float:
        return sum(g[key] for g in probe["groups"].values()) / len(probe["groups"])

    probes = []
    for rec in _training_records(out):
        pr = rec["result"]["curve"].get("state_adversary") or []
        if pr:
            flips = [group_mean(p, "sign_flip_share") for p in pr[1:]][-10:]
            probes.append(AdversaryProbe(
                rec["job"]["scenario"], rec["job"]["variant"], rec["job"]["seed"],
                first_ratio=group_mean(pr[0], "mean_ratio"), last_ratio=group_mean(pr[-1], "mean_ratio"),
                saturated=group_mean(pr[-1], "saturated_share"), sign_flips=sum(flips) / max(1, len(flips))))
    return probes


#: Both ablations compare methods whose critics differ (RM1-qsa's and MA-noise's read no b).
_CRITIC_ATTACK_CAVEAT = ("The critic attack descends each run's own critic, so where it is the worst of the three a "
                         "difference between two methods is partly one between their critics; the best response and "
                         "MAD attack the policy alone.")


def _qsa_section(idx, probes: Sequence[AdversaryProbe]) -> tuple[list[str], str | None]:
    """RM1-qsa against RM1 (and MA), clean, under the worst case and by attack, with its state adversaries'
    saturation beside RM1's. Returns the lines and the summary's line (None before its first paired row)."""
    L = ["## Ablation: RM1-qsa (RMAAC whose critic is q(s, a), no b input)", ""]
    qsa_scen = [s for s in ("cn", "pd") if any(k[:2] == (s, "rmaac-linear-qsa") for k in idx)]
    if not qsa_scen:
        return L + ["Not run yet: its jobs follow seeds 0-2 of every core cell.", ""], None
    L += ["Without b in its critic, RM1's state adversaries lose the critic's direct ∂q/∂b and follow only the "
          "gradient through the policy. Does the policy then hold up better under attack? Paired by seed, all "
          "agents:", ""]
    above, below = [], []
    for s in qsa_scen:
        parts = []
        for b, cond in (("rmaac-linear", "clean"), ("rmaac-linear", "worst-case"), ("maddpg", "worst-case")):
            if d := paired_difference(idx, s, "rmaac-linear-qsa", b, cond):
                parts.append(f"RM1-qsa − {LABELS[b]} {cond} {_fmt(d['mean'], d['ci95'])} (n={d['n']})")
                if b == "rmaac-linear" and cond == "worst-case":
                    sign = _sign(d)
                    if sign == 1:
                        above.append(s)
                    elif sign == -1:
                        below.append(s)
        by_attack = [f"{c} {_fmt(d['mean'], d['ci95'])}" for c in WORST
                     if (d := paired_difference(idx, s, "rmaac-linear-qsa", "rmaac-linear", c))]
        if by_attack:
            parts.append("RM1-qsa − RM1 by attack: " + ", ".join(by_attack))
        L.append(f"- {s}: " + ("; ".join(parts) if parts else "no paired rows yet"))
    text = (f"under the worst case, with 95 % confidence, RM1-qsa above RM1 in: {', '.join(above) or 'none'}; "
            f"below it in: {', '.join(below) or 'none'}; of {', '.join(qsa_scen)}")
    # Saturation, from the diagnostics' probes: the share of b's features within 5 % of ±ε at the end of training.
    sat = {m: [p.saturated for p in probes if p.variant == m and p.scenario in qsa_scen]
           for m in ("rmaac-linear-qsa", "rmaac-linear")}
    if sat["rmaac-linear-qsa"] and sat["rmaac-linear"]:
        q, r = sat["rmaac-linear-qsa"], sat["rmaac-linear"]
        text += (f"; share of its state adversaries' features with |b|/ε > 0.95 at the end of training: RM1-qsa "
                 f"{min(q):.3f}-{max(q):.3f} over {len(q)} runs, RM1 {min(r):.3f}-{max(r):.3f} over {len(r)} runs")
        if min(q) > 0.95:
            text += ", so they saturate without the critic's ∂q/∂b"
    return L + ["", text[0].upper() + text[1:] + ". " + _CRITIC_ATTACK_CAVEAT, ""], text


def ablation_sections(idx, scen: Sequence[str],
                      probes: Sequence[AdversaryProbe]) -> tuple[list[str], str | None, str | None]:
    """RM1-qsa against RM1; MA-noise against RM2 and MA, clean and under the worst case.
    Returns the lines and the summary's lines of RM1-qsa and of MA-noise (None before their first paired row)."""
    L, qsa_line = _qsa_section(idx, probes)
    # The noise-only control of RM2
    L += ["## Ablation: MA-noise (MADDPG whose actors train on s + N(0, I), RM2's noise without b)", "",
          "Does RM2's robustness come from its state adversaries or from the N(0, I) noise of f2 alone? Paired by "
          "seed, all agents:", ""]
    noise_scen = [s for s in scen if any(k[:2] == (s, "maddpg-noise") for k in idx)]
    # Under the worst case: where the state adversaries add to the noise, and where the noise alone helps.
    adds, noise_helps = [], []
    for s in noise_scen:
        parts = []
        for a, b in (("rmaac-gaussian", "maddpg-noise"), ("maddpg-noise", "maddpg")):
            for cond in ("clean", "worst-case"):
                d = paired_difference(idx, s, a, b, cond)
                if d:
                    parts.append(f"{LABELS[a]} − {LABELS[b]} {cond} {_fmt(d['mean'], d['ci95'])} (n={d['n']})")
                    if cond == "worst-case" and _sign(d) == 1:
                        (adds if a == "rmaac-gaussian" else noise_helps).append(s)
        # The worst case is the lowest of three attacks, and the critic attack follows each run's own critic
        # (RM2's reads b, MA-noise's does not): by attack, the policies' difference and the critics' part in it.
        by_attack = [f"{c} {_fmt(d['mean'], d['ci95'])}" for c in WORST
                     if (d := paired_difference(idx, s, "rmaac-gaussian", "maddpg-noise", c))]
        if by_attack:
            parts.append("RM2 − MA-noise by attack: " + ", ".join(by_attack))
        L.append(f"- {s}: " + ("; ".join(parts) if parts else "no paired rows yet"))
    if not noise_scen:
        L += ["Not run yet: its jobs follow seeds 0-2 of every core cell.", ""]
        return L, qsa_line, None
    text = (f"under the worst case, with 95 % confidence, RM2 above MA-noise (its state adversaries add to the noise) "
            f"in: {', '.join(adds) or 'none'}; MA-noise above MA (the noise alone helps) in: "
            f"{', '.join(noise_helps) or 'none'}; of {', '.join(noise_scen)}")
    L += ["", text[0].upper() + text[1:] + ". " + _CRITIC_ATTACK_CAVEAT, ""]
    return L, qsa_line, text


def diagnostics_section(probes: Sequence[AdversaryProbe], rel: Mapping[str, str]) -> list[str]:
    """|b|/ε, saturation and sign flips of every RMAAC run's state adversaries over training."""
    L = ["## State-adversary diagnostics", ""]
    if probes:
        L += ["On a fixed probe set of 1,024 true observations per group (the first a run collects), about 100 probes "
              "per run: mean |b|/ε at the first probe (before the first update round) and at the end, the share of "
              "features with |b|/ε > 0.95 at the end, and the mean share of b's signs flipped between consecutive "
              "probes over the last ten probes.", "",
              "| scenario | run | seed | |b|/ε first | |b|/ε last | saturated last | sign flips (last 10) |",
              "|---|---|---|---|---|---|---|"]
        for p in sorted(probes):
            L.append(f"| {p.scenario} | {LABELS.get(p.variant, p.variant)} | {p.seed} | {p.first_ratio:.3f} | "
                     f"{p.last_ratio:.3f} | {p.saturated:.3f} | {p.sign_flips:.3f} |")
        L += [""]
        if "state adversaries" in rel:
            L += [f"![state adversaries]({rel['state adversaries']})", ""]
    return L


def reproduce_section(base_rows) -> list[str]:
    """How to replay a clean row from the committed weights, one row at a time or all of them."""
    clean = sorted((r for r in base_rows if r["kind"] == "eval" and r["condition"] == "clean"),
                   key=lambda r: (r["scenario"], r["method"], r["seed"], r["team"]))
    if not clean:
        return []
    r = clean[0]
    return ["## Reproducing a row from the committed weights", "",
           "Every evaluation reads only `weights/<scenario>/<method>-s<seed>/` (`config.json` + `weights.pt`, "
           "loaded with `torch.load(weights_only=True)`). The clean row of "
           f"{r['scenario']}/{LABELS.get(r['method'], r['method'])}/seed {r['seed']} (team `{r['team']}`: "
           f"{float(r['mean_reward']):.4f}) is replayed by", "",
           "```bash",
           f"mgspa eval benchmarks/results/core/weights/{r['scenario']}/{r['method']}-s{r['seed']} "
           f"--episodes {r['episodes']} --seed {10_000 + int(r['seed'])} --num-envs {PROFILES['core'].eval_envs}",
           "```", "",
           "(the same computation: tests/test_store.py checks that it gives the row's number). Every clean row "
           "of the store is replayed from the weights alone, and compared with its committed value (agreeing "
           "within one standard error of its 400 test episodes), by", "",
           "```bash", "mgspa bench --profile core --out benchmarks/results/core --replay-clean", "```", ""]


def cost_section(out: Path, grid_jobs: Sequence[Any] | None, pending: Sequence[Any]) -> list[str]:
    """Each job kind's measured cost, and the price of the whole grid and of what is left of it."""
    costs, n_cpu = _costs(out)
    by_kind = _by_kind(costs)
    n_jobs = sum(len(v) for v in by_kind.values())
    L = ["## Measured cost of each job kind", "", "Seconds of the finished jobs (one torch thread each, two workers "
          "side by side on this workplace's 2-core x86-64 CPU, beside other work): a job's own CPU time where its "
          f"record has it ({n_cpu} of {n_jobs} jobs: the runner keeps it from commit 5e2aa04 on), else its wall "
          "time, which a paused grid or a process beside it inflates:", "",
          "| job kind | jobs | mean s | total s |", "|---|---|---|---|"]
    for k in sorted(by_kind):
        v = by_kind[k]
        L.append(f"| {k} | {len(v)} | {sum(v) / len(v):.0f} | {sum(v):.0f} |")
    L += [""]
    if grid_jobs is not None:
        def kinds(jobs):
            return [(_job_kind(j.kind, j.variant, j.condition, j.attack_options), j.scenario) for j in jobs]

        est, unknown = price_grid(costs, kinds(grid_jobs))
        L += [f"The whole core grid ({len(grid_jobs)} jobs), each priced at the mean of its kind in its scenario "
              f"(else of its kind): **{est / 3600:.1f} core-hours** "
              f"({unknown} jobs of kinds not measured yet left out): {est / 3600 / 2:.1f} h on this 2-core machine, "
              f"{est / 3600 / 16:.1f} h on 16 Ray workers, {est / 3600 / 64:.1f} h on 64 (each job is one core). "
              "Most of these are wall times of jobs that shared the 2 cores with other work (the load changed from "
              "session to session), so they overstate a job alone; docs/performance.md times runs alone."]
        if pending:
            est_left, _ = price_grid(costs, kinds(pending))
            L += ["", f"Left to run ({len(pending)} jobs, the stale best-response rows included): about "
                  f"**{est_left / 3600:.1f} core-hours**, {est_left / 3600 / 2:.1f} h with two workers.", ""]
        else:
            L += ["", "Left to run: nothing; every job of the grid has its record at the grid's current options.", ""]
    return L


def write_core_report(out_dir: str | Path, md_path: str | Path, *, fig_dir: str | Path, command: str,
                      grid_jobs: Sequence[Any] | None = None) -> str:
    """Writes the report of a ``core`` store to ``md_path`` (figures to ``fig_dir``); returns the Markdown."""
    out, md_path, fig_dir = Path(out_dir), Path(md_path), Path(fig_dir)
    base_rows, failures = collect_rows(out)
    # Best-response curves for the plateau figure, from the records (not kept in the flat rows).
    for r in base_rows:
        if r["condition"] == "best-response":
            rec = json.loads((out / "jobs" / f"eval__{r['scenario']}__{r['method']}__s{r['seed']}__best-response.json")
                             .read_text())
            br = rec["result"].get("best_response") or {}
            r["br_returns"] = br.get("adversary_returns")
            r["br_group_returns"] = br.get("group_returns")
            r["br_episodes_per_round"] = (br.get("options") or {}).get("episodes_per_round")
            r["br_options"] = br.get("options") or {}
    rows = derived_rows(base_rows)
    idx = _index(rows)
    commits = sorted({r["commit"] for r in base_rows if r.get("commit")})
    scen = [s for s in CORE_SCENARIOS if any(k[0] == s for k in idx)]
    methods = [m for m in ("rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg") if any(k[1] == m for k in idx)]
    study = budget_study(out)  # read once: the figure and the worst-case section both use it
    figs = _figures(out, rows, fig_dir, study=study)
    rel = {k: os.path.relpath(Path(v).resolve(), md_path.parent.resolve()) for k, v in figs.items()}
    L: list[str] = ["# Results: the paper's RMAAC experiments at the paper's scale", ""]
    L += ["Generated from the committed store `benchmarks/results/core/` alone by", "", f"```bash\n{command}\n```", ""]
    n_train = sum(1 for p in (out / "jobs").glob("train__*.json") if json.loads(p.read_text()).get("status") == "ok")
    L += [f"State of the grid: {n_train} training runs finished; {len(base_rows)} test rows; "
          f"{len(failures)} failed or skipped jobs. Package commit(s) of the results: "
          + ", ".join(f"`{c[:10]}`" for c in commits) + ".", ""]
    # The jobs the next run would do, read once: the finished count, the stale rows and the cost left.
    pending = pending_jobs(out, grid_jobs) if grid_jobs is not None else []
    if grid_jobs is not None:
        L += [f"Jobs of the core grid finished at its current options: {len(grid_jobs) - len(pending)} of "
              f"{len(grid_jobs)}.", ""]
    L += ["Protocol (Table tab_para): 10,000 training episodes of 25 steps, Adam lr 0.01 (state adversaries 0.005), "
          "γ 0.95, batch 1024, τ 0.01, 20 iteration steps per round, ε 0.5 (L∞), buffer 1e6, openai/maddpg's schedule "
          "(first round when the 25,600-frame warm-up ends, then one every 100 frames: 2,245 rounds). Every trained "
          "policy is tested for 400 episodes (the paper's 10,000 steps), 50 side by side, test seed 10,000 + the "
          "training seed, under: `clean`; `random` s + N(0, I); `trained` = the same seed's RM1 state adversaries "
          "(f1, s + b); `trained-f2` = the same seed's RM2 state adversaries (f2, s + N(b, I)); and `worst-case` = the "
          "lowest of a fresh best-response state adversary (trained against the frozen policy; budget below), "
          "the critic attack and the MAD attack (10 PGD steps of 0.25 ε), all within "
          "the same ε = 0.5 box.", ""]
    L += ["**Offset convention.** Rewards are raw: Σ over the 25 steps of the team's mean agent reward. The paper adds "
          "+100 to every figure; add 100 to compare with its plots. `all` = the mean over every agent of the "
          "scenario (teams weighted by agent count). A cell is mean ± 95 % Student-t half-width over seeds (n = "
          "seeds); comparisons are paired by seed and count as a difference only when the paired 95 % interval "
          "excludes 0.", ""]
    summary_at, summary = len(L), []  # the summary goes here once the sections below have computed it

    lines, learning_line = learning_section(out, idx, scen, methods, rel)
    L += lines
    lines, claim_lines = claims_section(idx, scen, methods)
    L += lines
    summary += claim_lines
    lines, worst_line = worst_case_section(out, idx, rows, base_rows, scen, methods, pending, study, rel)
    L += lines
    lines, sens = sensitivity_section(out, idx)
    L += lines
    probes = adversary_probes(out)
    lines, qsa_line, noise_line = ablation_sections(idx, scen, probes)
    L += lines
    L += diagnostics_section(probes, rel)
    L += reproduce_section(base_rows)
    L += cost_section(out, grid_jobs, pending)
    if failures:
        L += ["## Failed or skipped jobs", ""] + [f"- {f['id']} ({f['status']}): {str(f['error'])[:200]}" for f in failures] + [""]
    if worst_line:
        summary.append(worst_line)
    if qsa_line:
        summary.append(f"- RM1-qsa, RM1 without b in its critic: {qsa_line}.")
    if noise_line:
        summary.append(f"- MA-noise, RM2's noise without its state adversaries: {noise_line}.")
    if sens:
        summary.append(f"- How much the actions depend on the observation (spread over the visited states; change "
                       f"under the MAD attack): {sens[0].lower()}{sens[1:]}")
    summary.append(learning_line)
    complete = grid_jobs is not None and not pending
    state = ("every job of the grid is finished: these are the complete grid's verdicts" if complete
             else "a verdict with a scenario still open can change as seeds finish")
    L[summary_at:summary_at] = ["## Summary", "", f"Each line is worked out in its section below, from the same "
                                f"store; {state}.", "", *summary, ""]
    text = "\n".join(L)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text(text)
    return text
