"""The core report's statistics: intervals over seeds, paired differences, the derived rows, the verdicts,
and a report written from a synthetic store alone."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from torchrl_mgspa.bench.core_report import (
    AGENTS,
    WORST,
    derived_rows,
    interval,
    paired_difference,
    verdict,
    write_core_report,
)


def test_interval_is_the_student_t_half_width():
    from scipy import stats

    vals = [1.0, 2.5, 2.0, 4.0]
    mean, half = interval(vals)
    lo, hi = stats.t.interval(0.95, len(vals) - 1, loc=sum(vals) / 4, scale=stats.sem(vals))
    assert math.isclose(mean, 2.375) and math.isclose(half, (hi - lo) / 2, rel_tol=1e-9)
    assert interval([3.0]) == (3.0, None)


def _row(scen, method, seed, cond, team, mean, var=1.0):
    return {"scenario": scen, "method": method, "seed": seed, "condition": cond, "team": team,
            "mean_reward": mean, "var_reward": var}


def test_all_agents_are_weighted_by_team_size_and_worst_case_is_the_lowest_attack():
    rows = [_row("pd", "maddpg", 0, "clean", "adversary", -6.0), _row("pd", "maddpg", 0, "clean", "agent", 3.0)]
    rows += [_row("cn", "maddpg", 0, c, "agent", v) for c, v in (("best-response", -30.0), ("critic", -28.0),
                                                                   ("mad", -31.0))]
    out = derived_rows(rows)
    all_pd = [r for r in out if r["scenario"] == "pd" and r["team"] == "all"]
    assert len(all_pd) == 1 and all_pd[0]["mean_reward"] == pytest.approx((1 * -6.0 + 2 * 3.0) / 3)
    worst = [r for r in out if r["condition"] == "worst-case" and r["team"] == "agent"]
    assert len(worst) == 1 and worst[0]["mean_reward"] == -31.0 and worst[0]["worst_attack"] == "mad"
    # Without all three attacks there is no worst case (a missing attack could be the worst).
    assert not [r for r in derived_rows(rows[:-1]) if r["condition"] == "worst-case"]
    # worst-policy leaves out the critic attack (it descends the run's own critic), even where it is the lowest.
    rows[3]["mean_reward"] = -40.0  # the critic row
    out = derived_rows(rows)
    (w,) = [r for r in out if r["condition"] == "worst-case" and r["team"] == "agent"]
    (p,) = [r for r in out if r["condition"] == "worst-policy" and r["team"] == "agent"]
    assert (w["mean_reward"], w["worst_attack"]) == (-40.0, "critic") and (p["mean_reward"], p["worst_attack"]) == (
        -31.0, "mad")


def test_paired_difference_and_verdicts():
    rows = []
    for s in range(3):
        rows += [_row("cn", "rmaac-linear", s, "trained", "all", -20.0 + 0.1 * s),
                 _row("cn", "maddpg", s, "trained", "all", -22.0 - 0.2 * s),
                 _row("cn", "m3ddpg", s, "trained", "all", -20.0 + 0.1 * s + (0.5 if s else -0.5))]
    from torchrl_mgspa.bench.core_report import _index, _sign

    idx = _index(rows)
    d = paired_difference(idx, "cn", "rmaac-linear", "maddpg", "trained")
    diffs = [2.0 + 0.3 * s for s in range(3)]
    assert d["n"] == 3 and d["mean"] == pytest.approx(sum(diffs) / 3)
    assert d["ci95"] == pytest.approx(interval(diffs)[1])
    assert _sign(d) == 1
    m3 = paired_difference(idx, "cn", "rmaac-linear", "m3ddpg", "trained")
    assert _sign(m3) == 0  # the interval includes 0
    assert verdict({"cn": [1, 1]}, ["cn"]) == "reproduced"
    assert verdict({"cn": [1, 0]}, ["cn"]) == "not reproduced (intervals include 0 in: cn)"
    assert verdict({"cn": [1, -1], "pd": [1, 0]}, ["cn", "pd"]) == "refuted (against it: cn)"
    # The scenarios that support a claim are named beside those that do not.
    assert verdict({"cn": [1, -1], "pd": [1, 1]}, ["cn", "pd"]) == "refuted (against it: cn; supported in: pd)"
    assert verdict({"cc": [1, 1], "cn": [1, 0], "pd": [0, 0]}, ["cc", "cn", "pd"]) == \
        "not reproduced (intervals include 0 in: cn, pd; supported in: cc)"
    assert verdict({"cn": [1, None]}, ["cn"]).startswith("undecided")
    # One counterexample refutes a claim while other scenarios are still open; without one it waits.
    assert verdict({"cn": [-1, 0], "pd": [1, None]}, ["cn", "pd", "pp"]) == \
        "refuted (against it: cn; not run yet: pp; fewer than two seeds: pd)"
    assert verdict({"cn": [1, 0], "pd": [1, None]}, ["cn", "pd", "pp"]) == "undecided (scenarios not run yet: pp)"
    # Only the claimed scenarios decide: a contradiction elsewhere is reported, not a refutation.
    assert verdict({"cn": [1, 1], "ka": [-1, -1]}, ["cn"]) == "reproduced"


def test_agent_counts_match_the_environments():
    from torchrl_mgspa.envs import make_env
    from torchrl_mgspa.modules.actors import group_specs

    for scen, teams in AGENTS.items():
        env = make_env(scen, seed=0)
        try:
            assert {g: s.n_agents for g, s in group_specs(env).items()} == teams
        finally:
            env.close()


def _write_record(store, scenario, jid, kind, variant, seed, cond, teams, **extra):
    """One job record of a synthetic store; ``teams``: a reward (team ``agent``) or ``{team: reward}``."""
    teams = teams if isinstance(teams, dict) else {"agent": teams}
    job = {"id": jid, "kind": kind, "scenario": scenario, "variant": variant, "seed": seed,
           "run_dir": f"runs/{scenario}/{variant}-s{seed}", "condition": {"name": cond, "attack": "none"},
           "train": {"algo": "maddpg"}}
    result = {"teams": {t: {"mean_reward": v, "var_reward": 2.0} for t, v in teams.items()}, "episodes": 400,
              "attack": "none", **extra}
    rec = {"id": jid, "status": "ok", "job": job, "result": result, "commit": {"sha": "abc123"}, "wall_s": 5.0}
    (store / "jobs" / f"{jid}.json").write_text(json.dumps(rec))


def test_report_from_a_synthetic_store(tmp_path):
    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)

    def write(*args, **extra):
        _write_record(store, "cn", *args, **extra)

    for s in range(3):
        write(f"ref__cn__untrained__s{s}", "ref", "untrained", s, "clean", -24.0 - 0.1 * s)
        for m, base in (("rmaac-linear", -18.0), ("rmaac-gaussian", -18.5), ("maddpg", -19.0), ("m3ddpg", -19.2)):
            for cond, shift in (("clean", 0.0), ("trained", -2.0 if m.startswith("rmaac") else -4.0)):
                write(f"eval__cn__{m}__s{s}__{cond}", "eval", m, s, cond, base + shift + 0.05 * s)
    text = write_core_report(store, tmp_path / "docs" / "results.md", fig_dir=tmp_path / "docs" / "figures",
                             command="mgspa bench --report-only")
    assert (tmp_path / "docs" / "results.md").read_text() == text
    assert "+100" in text and "mgspa bench --report-only" in text and "`abc123" in text
    # RM1 is above both baselines under its own attack in cn (the only scenario run): not every claimed
    # scenario has run, so the f1 claim stays undecided and says which are missing.
    assert "**Verdict: undecided (scenarios not run yet: cc, pd, pp)" in text
    # The summary near the top repeats each verdict, as its section worked it out.
    summary = text.split("## Summary", 1)[1].split("\n## ", 1)[0]
    assert "- fig_test_mean (f1): **undecided (scenarios not run yet: cc, pd, pp)**." in summary
    assert text.index("## Summary") < text.index("## Do the methods learn?")
    assert "| cn | -17.95 ± 0.12 (n=3; Δ untrained 6.15 ± 0.37)" in text
    assert "Findings" not in text  # every method beats the untrained networks here


def test_ablations_are_learning_checked_against_their_own_untrained_networks(tmp_path):
    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)
    for s in range(3):
        _write_record(store, "cn", f"ref__cn__untrained__s{s}", "ref", "untrained", s, "clean", -24.0 - 0.1 * s)
        _write_record(store, "cn", f"eval__cn__rmaac-linear-qsa__s{s}__clean", "eval", "rmaac-linear-qsa", s,
                      "clean", -20.0 + 0.1 * s)
        _write_record(store, "cn", f"eval__cn__maddpg-noise__s{s}__clean", "eval", "maddpg-noise", s, "clean", -21.0)
        _write_record(store, "cn", f"eval__cn__rmaac-gaussian__s{s}__clean", "eval", "rmaac-gaussian", s, "clean",
                      -20.5 - 0.1 * s)
        # pd: the h = 4 run's agents learn against the untrained h = 4 networks, its adversary does not.
        _write_record(store, "pd", f"ref__pd__untrained@h4__s{s}", "ref", "untrained@h4", s, "clean",
                      {"adversary": -20.0, "agent": 5.0 + 0.1 * s})
        _write_record(store, "pd", f"eval__pd__rmaac-linear@h4__s{s}__clean", "eval", "rmaac-linear@h4", s,
                      "clean", {"adversary": -19.0, "agent": 4.0})
        _write_record(store, "pd", f"eval__pd__rmaac-linear@h4__s{s}__vs-untrained", "eval", "rmaac-linear@h4", s,
                      "vs-untrained", {"adversary": -20.5 + 0.3 * s, "agent": 9.0 + 0.2 * s})
    text = write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
    assert "| cn | all | -19.90 ± 0.25 (n=3; Δ untrained 4.20 ± 0.50) | -21.00 ± 0.00 (n=3; Δ untrained 3.10 ± 0.25) | – |" in text
    # The noise-only control of RM2, paired by seed.
    assert "- cn: RM2 − MA-noise clean 0.40 ± 0.25 (n=3)" in text
    assert "| pd | agent | – | – | 9.20 ± 0.50 (n=3; Δ untrained@h4 4.10 ± 0.25) |" in text
    findings = text.split("Findings", 1)[1].split("\n\n", 2)[1]
    assert findings.startswith("- pd/RM1-h4, team adversary: vs-untrained − untrained@h4 = -0.20 ± 0.75")
    assert "RM1-qsa" not in findings and "MA-noise" not in findings and "team agent" not in findings
    assert "**Verdict: undecided** — the h = 4 runs come after" not in text  # h = 4 rows are there


def test_worst_case_ranking_comes_with_paired_differences(tmp_path):
    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)
    # Worst case per method and seed (the lowest of the three attacks): RM2 above both baselines in
    # every seed, RM1 below MA in every seed.
    worst = {"rmaac-linear": (-33.0, -33.5, -34.0), "rmaac-gaussian": (-20.0, -21.0, -20.5),
             "maddpg": (-30.0, -31.0, -30.5), "m3ddpg": (-24.0, -28.0, -26.0), "maddpg-noise": (-22.0, -23.0, -21.0)}
    # The best response's training curve: the budget check reads it.
    curve = {"best_response": {"adversary_returns": [float(k) for k in range(60)], "options": {"episodes_per_round": 10, "max_episodes": 600, "min_rounds": 60}}}
    for m, by_seed in worst.items():
        for s, w in enumerate(by_seed):
            for cond, v in (("best-response", w), ("critic", w + 1.0), ("mad", w + 2.0)):
                _write_record(store, "cn", f"eval__cn__{m}__s{s}__{cond}", "eval", m, s, cond, v,
                              **(curve if cond == "best-response" else {}))
    text = write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
    assert "| cn | agent | 600 | 15 |" in text.split("Is the budget enough?", 1)[1]  # one curve per run
    # The ablation against RM2's noise alone, after the budget check (which once reused the scenario list's name).
    assert ("- cn: RM2 − MA-noise worst-case 1.50 ± 2.15 (n=3); MA-noise − MA worst-case 8.50 ± 2.15 (n=3); RM2 − "
            "MA-noise by attack: best-response 1.50 ± 2.15, critic 1.50 ± 2.15, mad 1.50 ± 2.15\n") in text
    assert "- cn: RM2 (-20.50) > M3 (-26.00) > MA (-30.50) > RM1 (-33.50)" in text
    assert "cn: RM1 − MA -3.00 ± 1.24, RM1 − M3 -7.50 ± 4.48, RM2 − MA 10.00 ± 0.00, RM2 − M3 5.50 ± 3.73." in text
    summary = text.split("## Summary", 1)[1].split("\n## ", 1)[0]
    assert ("- MA-noise, RM2's noise without its state adversaries: under the worst case, with 95 % confidence, RM2 "
            "above MA-noise (its state adversaries add to the noise) in: none; MA-noise above MA (the noise alone "
            "helps) in: cn; of cn.") in summary
    assert "cn RM2 1, RM1 4 of 4. Above both baselines with 95 % confidence, paired by seed: cn/RM2; below one of " \
           "them: cn/RM1." in summary


def test_sensitivity_section_pairs_the_action_measures_by_seed(tmp_path):
    from torchrl_mgspa.bench.core_report import sensitivity_section

    assert sensitivity_section(tmp_path) == ([], None)  # no records: no section
    (tmp_path / "sensitivity").mkdir()

    def row(method, seed, spread, mad):
        return {"scenario": "cn", "method": method, "seed": seed, "teams": {"agent": {
            "spread": spread, "mad_change": mad, "clean_reward": -20.0, "store_row": -20.0}}}

    rows = [row("maddpg", s, 0.35 + 0.01 * s, 0.55) for s in range(3)]
    rows += [row("rmaac-gaussian", s, 0.15 + 0.02 * s, 0.60 + 0.01 * s) for s in range(3)]
    (tmp_path / "sensitivity" / "a.json").write_text(json.dumps({"rows": rows}))
    # A later file's row replaces the earlier one of the same run.
    (tmp_path / "sensitivity" / "b.json").write_text(json.dumps({"rows": [row("maddpg", 2, 0.37, 0.55)]}))
    lines, summary = sensitivity_section(tmp_path)
    text = "\n".join(lines)
    assert "| cn | agent | 0.17 ± 0.05 (n=3) | 0.36 ± 0.02 (n=3) |" in text  # the spread: RM2, then MA
    assert summary == ("With 95 % confidence, paired by seed: RM2's spread below MA's in 1 of 1 scenario-teams, "
                       "above it in 0; RM2's change under MAD below MA's in 0 of 1 scenario-teams, above it in 1.")
    assert "Spearman" not in text  # without the store's rows: no correlation
    # With them: each run's clean − worst-case reward, here rising with its spread in rank (ρ = 1) but for
    # one swapped pair.
    spreads = {("maddpg", 0): 0.35, ("maddpg", 1): 0.36, ("maddpg", 2): 0.37, ("rmaac-gaussian", 0): 0.15,
               ("rmaac-gaussian", 1): 0.17, ("rmaac-gaussian", 2): 0.19}
    loss = {("maddpg", 0): 9.0, ("maddpg", 1): 10.0, ("maddpg", 2): 11.0, ("rmaac-gaussian", 0): 2.0,
            ("rmaac-gaussian", 1): 1.0, ("rmaac-gaussian", 2): 3.0}
    idx = {}
    for (m, seed), v in loss.items():
        idx.setdefault(("cn", m, "clean", "agent"), {})[seed] = {"mean_reward": -20.0}
        idx.setdefault(("cn", m, "worst-case", "agent"), {})[seed] = {"mean_reward": -20.0 - v}
    lines, summary = sensitivity_section(tmp_path, idx)
    text = "\n".join(lines)
    assert summary.endswith("; across runs, a larger spread goes with a larger worst-case loss (Spearman, p < 0.05) "
                            "in 1 of 1 scenario-teams.")
    from scipy.stats import spearmanr

    rho, p = spearmanr([spreads[k] for k in loss], list(loss.values()))
    assert f"| cn | agent | 6 | {rho:.2f} | {p:.3f} |" in text and 0.8 < rho < 1.0


def test_best_response_budget_statistics():
    from torchrl_mgspa.bench.core_report import _br_rule, _late_gain

    fixed = {"episodes_per_round": 10, "max_episodes": 1000, "min_rounds": 100, "window": 5, "tol": 0.02}
    rising = [{"scenario": "cc", "method": m, "seed": 0, "br_returns": [float(i) for i in range(100)],
               "br_options": fixed} for m in ("a", "b")]
    flat = [{"scenario": "cc", "method": m, "seed": 0, "br_returns": [5.0 + (i % 2) * 0.1 * k for i in range(100)],
             "br_options": fixed} for k, m in enumerate(("a", "b"))]
    g = _late_gain(rising)
    assert g["n"] == 2 and g["mean"] == pytest.approx(20.0) and g["total"] == pytest.approx(80.0)
    assert abs(_late_gain(flat)["mean"]) < 1e-9
    assert _late_gain([{**rising[0], "br_returns": [1.0] * 59}]) is None  # too short to compare windows
    assert list(g["by"]) == [("cc", "all teams (sum)", 1000)]  # no per-group curves and no team rows: the sum
    # Per group where the record keeps them: pp's prey still rising, its predators flat.
    teams = {"br_group_returns": {"agent": [float(i) for i in range(100)], "adversary": [3.0] * 100},
             "br_returns": [3.0 + i for i in range(100)], "br_options": fixed}
    pp = [{"scenario": "pp", "method": "a", "seed": s, "team": t, **teams} for s in (0, 1) for t in ("all", "agent")]
    by = _late_gain(pp)["by"]
    assert by[("pp", "agent", 1000)]["n"] == 2 and by[("pp", "agent", 1000)]["mean"] == pytest.approx(20.0)
    assert by[("pp", "adversary", 1000)]["mean"] == pytest.approx(0.0) and _late_gain(pp)["n"] == 4
    # A one-team run without per-group curves: its sum is that team's curve.
    one = [{**rising[0], "team": t} for t in ("all", "agent")]
    assert list(_late_gain(one)["by"]) == [("cc", "agent", 1000)]
    # Curves of another budget are kept apart: a short run says nothing of a longer one's plateau.
    longer = {**fixed, "max_episodes": 4000}
    mixed = _late_gain(rising + [{**flat[0], "method": "c", "br_options": longer}])["by"]
    assert mixed[("cc", "all teams (sum)", 1000)]["n"] == 2 and mixed[("cc", "all teams (sum)", 4000)]["n"] == 1
    assert _br_rule(rising) == "a fixed budget of 1,000 episodes, 10 per round"
    assert "plateau rule" in _br_rule([{**rising[0], "br_options": {**fixed, "min_rounds": 10}}])


def test_budget_study_reads_the_stores_br_budget_records(tmp_path):
    from torchrl_mgspa.bench.core_report import budget_study

    assert budget_study(tmp_path) is None
    (tmp_path / "br_budget").mkdir()
    rows = [{"run": "benchmarks/results/core/weights/cc/rmaac-linear-s0", "budget": b, "stopped": "budget",
             "teams": {"agent": r}} for b, r in ((1000, -40.0), (4000, -41.0))]
    rows += [{"run": "w/pd/maddpg-s1", "budget": b, "stopped": "budget", "teams": {"adversary": r, "agent": -r}}
             for b, r in ((1000, -5.0), (4000, -6.5))]
    rows.append({"run": "w/pd/maddpg-s1", "budget": None, "stopped": "plateau", "teams": {"agent": 0.0}})
    (tmp_path / "br_budget" / "a.json").write_text(json.dumps({"rows": rows}))
    st = budget_study(tmp_path)
    assert st["budgets"] == [1000, 4000]
    assert st["runs"][("cc", "rmaac-linear-s0", "agent")] == {1000: -40.0, 4000: -41.0}
    diffs = [-1.0, -1.5, 1.5]
    m, h = interval(diffs)
    (g,) = st["gains"]
    assert g["n"] == 3 and g["mean"] == pytest.approx(m) and g["ci95"] == pytest.approx(h) and g["min"] == -1.5
    assert g["min_at"] == ("pd", "maddpg-s1", "adversary")
    # A third budget on one run: steps from the smallest to each, and from the second largest to the largest.
    rows.append({"run": "w/pd/maddpg-s1", "budget": 8000, "stopped": "budget", "teams": {"adversary": -6.0}})
    (tmp_path / "br_budget" / "a.json").write_text(json.dumps({"rows": rows}))
    steps = [(g["from"], g["to"], g["n"]) for g in budget_study(tmp_path)["gains"]]
    assert steps == [(1000, 4000, 3), (1000, 8000, 1), (4000, 8000, 1)]
    assert budget_study(tmp_path)["prey"] == {}
    # br_long.py's rows also split pp's prey reward; they are kept per run and budget.
    split = {"boundary_penalty": -38.0, "rest": -7.0, "share_of_steps_outside_box": 0.5}
    rows.append({"run": "w/pp/m3ddpg-s0", "budget": 4000, "stopped": "budget", "teams": {"agent": -45.0},
                 "prey": split})
    (tmp_path / "br_budget" / "a.json").write_text(json.dumps({"rows": rows}))
    assert budget_study(tmp_path)["prey"] == {("pp", "m3ddpg-s0"): {4000: split}}
    # The figure of reward against budget: made from these records alone.
    from torchrl_mgspa.bench.core_report import _figures

    figs = _figures(tmp_path, [], tmp_path / "figs", study=budget_study(tmp_path))
    assert Path(figs["best-response budget"]).stat().st_size > 0


def test_team_games_are_checked_per_team_against_untrained_opponents(tmp_path):
    """pd: both teams learn, so the clean `all` reward falls below the untrained networks'; that is
    no finding. A team that does not beat the untrained networks when it plays them is one."""
    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)

    def write(*args):
        _write_record(store, "pd", *args)

    for s in range(3):
        write(f"ref__pd__untrained__s{s}", "ref", "untrained", s, "clean", {"adversary": -26.0 - s, "agent": 6.0 + s})
        write(f"eval__pd__maddpg__s{s}__clean", "eval", "maddpg", s, "clean", {"adversary": -14.0, "agent": 4.5 + s})
        # The trained agents beat untrained adversaries; the trained adversary does not beat untrained agents.
        write(f"eval__pd__maddpg__s{s}__vs-untrained", "eval", "maddpg", s, "vs-untrained",
              {"adversary": -26.0 - s + (0.5 if s == 1 else -0.5), "agent": 16.0 + s})
    text = write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
    assert "| pd | agent | 17.00 ± 2.48 (n=3; Δ untrained 10.00 ± 0.00) |" in text
    write("eval__pd__m3ddpg__s0__clean", "eval", "m3ddpg", 0, "clean", {"adversary": -14.0, "agent": 4.5})
    text = write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
    findings = text.split("Findings")[1].split("\n\n")[1]
    assert "pd/M3, team agent: trained, but its vs-untrained test has not run yet" in findings
    assert "pd/MA, team adversary: vs-untrained − untrained = -0.17" in findings
    assert "pd/MA, team agent" not in findings and "pd/MA: clean" not in findings
    assert "Investigated" not in findings
    # A finding that was looked into carries the store's conclusion and record; the others do not.
    # A finding that was looked into carries the store's conclusion, record and the seeds it covered; the
    # others do not. A seed that finishes after the investigation is named, in the finding and the summary.
    def investigated(seeds):
        (store / "investigations.json").write_text(json.dumps({"findings": [
            {"finding": "pd/MA, team adversary", "seeds": seeds, "conclusion": "seed noise", "record": "docs/records/x/"},
            {"finding": "cn/RM1", "seeds": [0], "conclusion": "no longer a finding", "record": "docs/records/y/"}]}))
        text = write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
        findings = text.split("Findings")[1].split("\n\n")[1]
        line = [x for x in findings.splitlines() if x.startswith("- pd/MA, team adversary")][0]
        summary = [x for x in text.splitlines() if x.startswith("- Learning check:")][0]
        assert findings.count("Investigated") == 1
        return line, summary

    line, summary = investigated([0, 1, 2])
    assert line.endswith(". Investigated (seeds 0-2): seed noise (`docs/records/x/`)")
    # The missing vs-untrained tests of pd/M3 want a job, not an investigation.
    assert summary.endswith("; every one investigated in all its seeds."), summary
    line, summary = investigated([0, 2])
    assert line.endswith(". Investigated (seeds 0, 2): seed noise (`docs/records/x/`); seed(s) 1 finished since "
                         "and not investigated yet")
    assert "pd/MA, team adversary (seeds 1)" in summary
    for bad, match in [({"finding": "pd/MA, team adversary"}, r"lacks \['conclusion', 'record', 'seeds'\]"),
                       ({"finding": "pd/MA, team adversary", "seeds": [], "conclusion": "c", "record": "r"},
                        "'seeds' must be a non-empty list"),
                       ({"finding": "pd/MA, team adversary", "seeds": ["0"], "conclusion": "c", "record": "r"},
                        "'seeds' must be a non-empty list")]:
        (store / "investigations.json").write_text(json.dumps({"findings": [bad]}))
        with pytest.raises(ValueError, match=match):
            write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
    (store / "investigations.json").unlink()
    # No `all` row is made of two teams' separate tests.
    from torchrl_mgspa.bench.core_report import derived_rows

    rows = [_row("pd", "maddpg", 0, "vs-untrained", t, 1.0) for t in ("adversary", "agent")]
    assert not [r for r in derived_rows(rows) if r["team"] == "all"]


def test_own_attack_section_pairs_each_method_with_the_perturbation_it_trained_under():
    from torchrl_mgspa.bench.core_report import _index, own_attack_section

    rows = []
    for s in range(3):
        rows += [_row("cn", "rmaac-linear", s, "clean", "all", -20.0 - 0.1 * s),
                 _row("cn", "rmaac-linear", s, "trained", "all", -19.0 - 0.1 * s + 0.05 * (s - 1)),
                 # RM2's own perturbation is trained-f2; its `trained` row (RM1's adversaries) must not be used
                 _row("cn", "rmaac-gaussian", s, "clean", "all", -20.0),
                 _row("cn", "rmaac-gaussian", s, "trained", "all", -10.0),
                 _row("cn", "rmaac-gaussian", s, "trained-f2", "all", -21.0 + 0.2 * s),
                 _row("cn", "maddpg", s, "clean", "all", -16.0),
                 _row("cn", "maddpg", s, "trained", "all", -23.0 + 0.1 * s)]
    text = "\n".join(own_attack_section(_index(rows), ["cn"], ["rmaac-linear", "rmaac-gaussian", "maddpg"]))
    rm1 = interval([1.0 + 0.05 * (s - 1) for s in range(3)])
    rm2 = interval([-1.0 + 0.2 * s for s in range(3)])
    ma = interval([-7.0 + 0.1 * s for s in range(3)])
    assert (f"| cn | all | {rm1[0]:.2f} ± {rm1[1]:.2f} (n=3) | {rm2[0]:.2f} ± {rm2[1]:.2f} (n=3) | "
            f"{ma[0]:.2f} ± {ma[1]:.2f} (n=3) |") in text
    # Only RMAAC methods whose paired interval lies above 0 are named.
    assert text.rstrip().endswith("with 95 % confidence: cn/RM1.")
    assert own_attack_section(_index([]), ["cn"], ["maddpg"]) == []


def test_an_rmaac_finding_names_its_reward_under_its_own_training_perturbation(tmp_path):
    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)

    def write(*args):
        _write_record(store, "cn", *args)

    for s in range(3):
        write(f"ref__cn__untrained__s{s}", "ref", "untrained", s, "clean", -24.0)
        write(f"eval__cn__rmaac-linear__s{s}__clean", "eval", "rmaac-linear", s, "clean", -24.0 + (0.5, -0.5, 0.1)[s])
        write(f"eval__cn__rmaac-linear__s{s}__trained", "eval", "rmaac-linear", s, "trained", -20.0 + 0.1 * s)
    text = write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
    own = interval([4.0 + 0.1 * s for s in range(3)])
    # Seed by seed, from each row's variance (2.0 over 400 episodes: a 95 % half-width of 0.20 on a
    # difference): +0.5 is above, -0.5 below, +0.1 neither.
    assert (f"- cn/RM1: clean − untrained = 0.03 ± {interval([0.5, -0.5, 0.1])[1]:.2f} over 3 seed(s): not above the "
            f"untrained networks with 95 % confidence; seed by seed (each seed's test episodes, 95 %): above in 1, "
            f"below in 1, of 3; under its own training perturbation (`trained`) − untrained "
            f"clean = {own[0]:.2f} ± {own[1]:.2f} (n=3)") in text
    assert "Better under its own perturbation than clean, with 95 % confidence: cn/RM1." in text


def test_grid_pricing_uses_the_scenario_and_the_best_response_budget():
    from torchrl_mgspa.bench.core_report import _job_kind, price_grid

    br = {"name": "best-response"}
    assert _job_kind("eval", "maddpg", br, {"max_episodes": 4000}) == "eval best-response (4,000 episodes)"
    assert _job_kind("eval", "maddpg", {"name": "clean"}, None) == "eval clean"
    assert _job_kind("train", "rmaac-linear@h4", None, None) == "train rmaac-linear@h"
    costs = {("train rmaac-linear", "cn"): [100.0, 200.0], ("train rmaac-linear", "pp"): [1000.0],
             ("eval best-response (4,000 episodes)", "cc"): [40.0]}
    est, unknown = price_grid(costs, [
        ("train rmaac-linear", "cn"),            # its scenario's mean: 150
        ("train rmaac-linear", "ka"),            # not run in ka: the kind's mean anywhere, 1300 / 3
        ("train rmaac-linear-qsa", "pp"),        # an ablation not run yet: RM1's training in pp, 1000
        ("eval best-response (4,000 episodes)", "pp"),  # 40
        ("eval best-response (8,000 episodes)", "pp"),  # never measured: the 4,000 budget's, scaled: 80
        ("eval laplace", "pp"),                  # never measured: left out
    ])
    assert est == pytest.approx(150 + 1300 / 3 + 1000 + 40 + 80) and unknown == 1
    # In its own scenario the largest measured budget wins over other scenarios'.
    costs[("eval best-response (1,000 episodes)", "pp")] = [30.0]
    est, _ = price_grid(costs, [("eval best-response (8,000 episodes)", "pp")])
    assert est == pytest.approx(240)


def test_costs_take_a_records_cpu_time_where_it_has_one(tmp_path):
    from torchrl_mgspa.bench.core_report import _costs

    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)
    _write_record(store, "cn", "eval__cn__maddpg__s0__clean", "eval", "maddpg", 0, "clean", -19.0)  # wall 5.0
    _write_record(store, "cn", "eval__cn__maddpg__s1__clean", "eval", "maddpg", 1, "clean", -19.0)
    p = store / "jobs" / "eval__cn__maddpg__s1__clean.json"
    rec = json.loads(p.read_text())
    rec.update(wall_s=90.0, cpu_s=4.0)  # a job paused for most of its wall time
    p.write_text(json.dumps(rec))
    costs, n_cpu = _costs(store)
    assert sorted(costs[("eval clean", "cn")]) == [4.0, 5.0] and n_cpu == 1


def test_constant_shift_section_pairs_rewards_by_seed_and_names_constant_adversaries(tmp_path):
    from torchrl_mgspa.bench.core_report import constant_shift_section

    def row(method, cond, seed, spread, clean, under_b, under_mean_b):
        return {"scenario": "cn", "method": method, "seed": seed, "condition": cond,
                "b": {"agent": {"sign_constancy": 1.0 - spread, "spread_over_eps": spread}},
                "teams": {"agent": {"clean": clean, "under_b": under_b, "under_mean_b": under_mean_b,
                                    "store_row": under_b}}}

    assert constant_shift_section(tmp_path) == []
    (tmp_path / "const_shift").mkdir()
    rows = [row("rmaac-linear", "trained", 0, 0.0, -20.0, -18.0, -18.5),
            row("rmaac-linear", "trained", 1, 0.5, -21.0, -20.0, -20.0),
            row("maddpg", "trained", 0, 0.0, -16.0, -22.0, -19.0)]
    (tmp_path / "const_shift" / "a.json").write_text(json.dumps({"rows": rows}))
    text = "\n".join(constant_shift_section(tmp_path))
    # RM1 over its two seeds: under b − clean = 2 and 1, under b̄ − b = −0.5 and 0.
    lo, hi = interval([2.0, 1.0]), interval([-0.5, 0.0])
    assert f"| cn | RM1 | agent | 2 | 0.75 | 0.25 | {lo[0]:.2f} ± {lo[1]:.2f} |" in text
    assert f"| {hi[0]:.2f} ± {hi[1]:.2f} |" in text
    assert "| cn | MA | agent | 1 | 1.00 | 0.00 | -6.00 | -3.00 | 3.00 |" in text
    # MA's seed-0 row met RM1 seed 0's state adversaries: one constant adversary, named once, as RM1's.
    assert text.count("cn RM1 s0 (group agent)") == 1 and "MA s0 (group" not in text
    # A later record replaces the same run's row.
    (tmp_path / "const_shift" / "b.json").write_text(json.dumps({"rows": [row("maddpg", "trained", 0, 0.0, -16.0,
                                                                              -22.0, -22.0)]}))
    assert "| cn | MA | agent | 1 | 1.00 | 0.00 | -6.00 | -6.00 | 0.00 |" in "\n".join(constant_shift_section(tmp_path))


def test_a_finding_says_whether_it_is_below_or_only_not_above_the_untrained_networks():
    from torchrl_mgspa.bench.core_report import _not_above

    assert "**below** the untrained networks" in _not_above({"mean": -6.54, "ci95": 3.78, "n": 2})
    assert "not above the untrained networks" in _not_above({"mean": 0.83, "ci95": 27.07, "n": 2})
    assert "no interval" in _not_above({"mean": -6.0, "ci95": None, "n": 1})


def test_qsa_ablation_pairs_with_rm1_by_attack_and_reads_saturation_from_the_probes(tmp_path):
    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)
    # RM1-qsa below RM1 under every attack in every seed on cn (by 2, 3 and 4 ± a seed's 0.1).
    for s in range(3):
        for m, shift in (("rmaac-linear", 0.0), ("rmaac-linear-qsa", -1.0), ("maddpg", 0.5)):
            for cond, v in (("clean", -18.0), ("best-response", -30.0), ("critic", -29.0), ("mad", -28.0)):
                delta = 0.0 if cond == "clean" else shift * (2 + WORST.index(cond)) + 0.1 * s * shift
                _write_record(store, "cn", f"eval__cn__{m}__s{s}__{cond}", "eval", m, s, cond, v + delta)
        # The training records' state-adversary probes: RM1-qsa saturates (0.98), RM1 too (0.97).
        for m, sat in (("rmaac-linear", 0.97), ("rmaac-linear-qsa", 0.98)):
            probes = [{"episode": e, "frames": 25 * e, "update": e // 4,
                       "groups": {"agent": {"mean_ratio": sat, "saturated_share": sat, "sign_flip_share": 0.1}}}
                      for e in (0, 100)]
            curve = {"team_reward": {"agent": [-20.0, -19.0]}, "episodes_per_point": 100, "state_adversary": probes}
            _write_record(store, "cn", f"train__cn__{m}__s{s}", "train", m, s, "train", -19.0, curve=curve)
    text = write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x")
    section = text.split("## Ablation: RM1-qsa", 1)[1].split("\n## ", 1)[0]
    # Worst case = the best response, 2 below RM1's (+ 0.1 per seed): -2.10 ± 0.25 over three seeds.
    assert ("- cn: RM1-qsa − RM1 clean 0.00 ± 0.00 (n=3); RM1-qsa − RM1 worst-case -2.10 ± 0.25 (n=3); RM1-qsa − MA "
            "worst-case -3.15 ± 0.37 (n=3); RM1-qsa − RM1 by attack: best-response -2.10 ± 0.25, critic -3.10 ± "
            "0.25, mad -4.10 ± 0.25") in section
    summary = text.split("## Summary", 1)[1].split("\n## ", 1)[0]
    assert ("- RM1-qsa, RM1 without b in its critic: under the worst case, with 95 % confidence, RM1-qsa above RM1 "
            "in: none; below it in: cn; of cn; share of its state adversaries' features with |b|/ε > 0.95 at the end "
            "of training: RM1-qsa 0.980-0.980 over 3 runs, RM1 0.970-0.970 over 3 runs, so they saturate without "
            "the critic's ∂q/∂b.") in summary


def test_history_claim_pairs_h4_with_rm1_by_seed_under_its_own_adversaries():
    from torchrl_mgspa.bench.core_report import CORE_SCENARIOS, _index, claims_section

    def rows_for(pp_shift):
        rows = []
        for scen in CORE_SCENARIOS:
            shift = pp_shift if scen == "pp" else 1.0
            for s in range(3):
                for cond, v in (("clean", -20.0), ("trained", -22.0)):
                    rows += [_row(scen, "rmaac-linear", s, cond, "all", v + 0.3 * s),
                             _row(scen, "rmaac-linear@h4", s, cond, "all", v + 0.3 * s + shift + 0.1 * s)]
        return rows

    def history(rows):
        lines, summary = claims_section(_index(rows), list(CORE_SCENARIOS), ["rmaac-linear"])
        text = "\n".join(lines)
        return text.split("### tab_hisotry", 1)[1], [x for x in summary if "tab_hisotry" in x][0]

    d = interval([1.0 + 0.1 * s for s in range(3)])
    section, summary = history(rows_for(1.0))
    assert summary == "- tab_hisotry: **reproduced**."
    assert f"cn: trained {d[0]:.2f} ± {d[1]:.2f} (n=3), clean {d[0]:.2f} ± {d[1]:.2f} (n=3)" in section
    # One scenario where h = 4 is below Markov RM1 in every seed refutes "in all five scenarios".
    section, summary = history(rows_for(-1.0))
    assert summary.startswith("- tab_hisotry: **refuted (against it: pp; supported in: cc, cn, pd, ka")
    # Without seeds in every scenario there is no verdict.
    section, summary = history([r for r in rows_for(1.0) if r["scenario"] != "ka"])
    assert "undecided" in summary and "ka: " not in section


def test_the_page_says_when_the_grid_is_complete(tmp_path):
    from torchrl_mgspa.bench.grid import Job

    store = tmp_path / "store"
    (store / "jobs").mkdir(parents=True)
    jobs = []
    for s in range(3):
        _write_record(store, "cn", f"ref__cn__untrained__s{s}", "ref", "untrained", s, "clean", -24.0)
        for m in ("rmaac-linear", "maddpg"):
            jid = f"eval__cn__{m}__s{s}__clean"
            job = Job(id=jid, kind="eval", scenario="cn", variant=m, seed=s, run_dir=f"runs/cn/{m}-s{s}",
                      train={"algo": "maddpg"}, condition={"name": "clean", "attack": "none"}, episodes=400)
            jobs.append(job)
            _write_record(store, "cn", jid, "eval", m, s, "clean", -19.0 + 0.1 * s)
            rec = json.loads((store / "jobs" / f"{jid}.json").read_text())
            rec["job"] = job.to_dict()  # the runner's skip test: the record is exactly this job's
            (store / "jobs" / f"{jid}.json").write_text(json.dumps(rec))

    def page():
        return write_core_report(store, tmp_path / "results.md", fig_dir=tmp_path / "figures", command="x",
                                 grid_jobs=jobs)

    text = page()
    assert "finished at its current options: 6 of 6." in text
    assert "every job of the grid is finished: these are the complete grid's verdicts." in text
    assert "Left to run: nothing;" in text and "still open can change" not in text
    (store / "jobs" / "eval__cn__maddpg__s2__clean.json").unlink()
    text = page()
    assert "finished at its current options: 5 of 6." in text
    assert "a verdict with a scenario still open can change as seeds finish." in text
    assert "Left to run (1 jobs" in text and "Left to run: nothing" not in text
