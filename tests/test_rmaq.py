"""RMAQ: the observation-based stage-game solver, exact evaluation, best responses, the learner, the CLI."""

import json

import numpy as np
import pytest
from scipy.optimize import linprog

from torchrl_mgspa.envs.tabular import TabularMGSPA, two_player_game
from torchrl_mgspa.rmaq import (
    RMAQ,
    MatrixGameSolver,
    StageGameSolver,
    attacked_returns,
    evaluate_policy,
    exploitability,
    joint_adversary,
    product_team_table,
    robust_value_iteration,
    solve_matrix_game,
)

UNIFORM = [np.full((2, 2), 0.5), np.full((2, 2), 0.5)]


def _det(actions_by_obs):
    pi = np.zeros((2, 2))
    pi[[0, 1], actions_by_obs] = 1.0
    return pi


NE_1 = [_det([1, 1]), _det([1, 0])]  # the paper's pi*_1


def _random_game(rng, n_agents, n_states, na=2, nb=2, gamma=0.9):
    A, B = (na,) * n_agents, (nb,) * n_agents
    r1 = rng.random((n_states, *A, *B))
    p = rng.random((n_states, *A, *B, n_states))
    p /= p.sum(-1, keepdims=True)
    f = []
    for _ in range(n_agents):
        fi = np.zeros((n_states, nb), dtype=int)
        for s in range(n_states):
            others = rng.permutation([x for x in range(n_states) if x != s])[: nb - 1]
            fi[s] = [s, *others]  # b = 0 leaves the state unchanged
        f.append(fi)
    return TabularMGSPA(
        reward=np.broadcast_to(r1, (n_agents, *r1.shape)).copy(),
        transition=p,
        perturbation=f,
        action_sizes=A,
        perturbation_sizes=B,
        gamma=gamma,
    )


# ---- exact evaluation and best responses ---------------------------------------------------------
def test_uniform_robust_equilibrium_is_exactly_50_and_unexploitable():
    g = two_player_game()
    v = evaluate_policy(g, product_team_table(g, UNIFORM), joint_adversary(g, UNIFORM))
    assert np.abs(v - 50.0).max() < 1e-9  # 1 / (2 (1 - 0.99))
    ex = exploitability(g, UNIFORM, UNIFORM)
    assert max(ex["per_state"].values()) < 1e-9
    assert max(ex["initial"].values()) < 1e-9


def test_clean_nash_equilibrium_is_100_unperturbed_and_exploited_by_state_adversaries():
    g = two_player_game()
    no_attack = [np.array([[1.0, 0.0], [1.0, 0.0]])] * 2
    v = evaluate_policy(g, product_team_table(g, NE_1), joint_adversary(g, no_attack))
    assert np.abs(v - 100.0).max() < 1e-8
    ex = exploitability(g, NE_1, no_attack)
    # adversary 2 flips player 2's observation: the players never get a reward again
    assert ex["per_state"]["adversary_1"] > 99.0
    # an agent deviation cannot beat 100
    assert ex["per_state"]["agent_0"] < 1e-9 and ex["per_state"]["agent_1"] < 1e-9


def test_agent_best_response_finds_a_profitable_deviation():
    g = two_player_game()
    # player 1 always plays 1, player 2 always plays 1, nobody perturbs: stuck in s1 with no reward
    const = [_det([1, 1]), _det([1, 1])]
    no_attack = [np.array([[1.0, 0.0], [1.0, 0.0]])] * 2
    ex = exploitability(g, const, no_attack)
    assert ex["value"][0, 1] == pytest.approx(0.0, abs=1e-9)
    assert ex["per_state"]["agent_1"] == pytest.approx(100.0, abs=1e-6)  # switch to pi*_1's reaction


def test_attacked_returns_re_flat_ne_falls():
    g = two_player_game()
    acc_re, acc_ne = [], []
    for p in (0.0, 0.25, 0.5, 0.75, 1.0):
        adv = joint_adversary(g, [np.array([[1 - p, p], [1 - p, p]])] * 2)
        acc_re.append(attacked_returns(g, product_team_table(g, UNIFORM), adv, steps=100)[0][0])
        acc_ne.append(attacked_returns(g, product_team_table(g, NE_1), adv, steps=100)[0][0])
    assert np.ptp(acc_re) < 1e-9 and acc_re[0] == pytest.approx(50.0)
    assert acc_ne[0] == pytest.approx(100.0)
    assert acc_ne[0] > acc_ne[1] > acc_ne[2]  # falls as the attack probability grows to 1/2
    assert min(acc_ne) < acc_re[0]  # and drops below the robust policy


# ---- the stage game ----------------------------------------------------------------------------
def test_matrix_game_solver_matches_linprog_and_warm_start_is_certified():
    rng = np.random.default_rng(3)
    solver = MatrixGameSolver()
    H = rng.normal(size=(6, 9))
    for _ in range(30):
        H[rng.integers(6), rng.integers(9)] += 1e-3 * rng.normal()
        sol = solver.solve(H)
        m, k = H.shape
        ref = linprog(
            np.r_[np.zeros(k), -1.0], A_ub=np.hstack([-H, np.ones((m, 1))]), b_ub=np.zeros(m),
            A_eq=np.r_[np.ones(k), 0.0][None], b_eq=[1.0], bounds=[(0, None)] * k + [(None, None)], method="highs",
        )
        assert sol.value == pytest.approx(-ref.fun, abs=1e-9)
        assert (sol.y @ H).max() - (H @ sol.x).min() <= 1e-9  # recomputed here, not trusted
    assert solver.warm_hits > 0  # the warm start is used, and passed the same checks
    mp = solve_matrix_game(np.array([[1.0, -1.0], [-1.0, 1.0]]))
    assert np.allclose(mp.x, 0.5) and abs(mp.value) < 1e-12


@pytest.mark.parametrize("n_agents,n_states", [(1, 2), (1, 3), (2, 2), (2, 3)])
def test_stage_solution_is_exact_on_random_shared_reward_games(n_agents, n_states):
    rng = np.random.default_rng(10 * n_agents + n_states)
    for _ in range(5):
        g = _random_game(rng, n_agents, n_states)
        q = rng.random((n_states, g.num_joint_actions, g.num_joint_perturbations))
        solver = StageGameSolver(g)
        sol = solver.solve(q)
        assert sol.gap < 1e-9
        # independent check of the correlated equilibrium: no joint team policy and no (s, b) row beats it
        M = solver.payoff(q)
        H = M[solver.rows[:, 0], solver.rows[:, 1]] - sol.reference[solver.rows[:, 0], None]
        lower = (H @ sol.team_mixture).min()
        assert lower >= max(H[:, k].min() for k in range(H.shape[1])) - 1e-9
        y = sol.adversary_joint[solver.rows[:, 0], solver.rows[:, 1]] * sol.state_weights[solver.rows[:, 0]]
        assert (y @ H).max() <= lower + 1e-9  # nature's strategy caps every deterministic team policy
        # policies see only observations: one table for every true state
        assert np.allclose(sol.team_table, sol.team_table[:1])
        prod = solver.solve(q, product=True)
        if n_agents == 1:
            assert sol.team_product and sol.adversary_product and prod.product_loss == 0.0
        assert prod.team_product  # what is reported is a product policy ...
        if prod.product_loss < 1e-9:
            assert prod.gap < 1e-8  # ... certified optimal when the loss is zero
            if prod.adversary_product:
                assert prod.max_exploitability < 1e-7, prod.exploitability
        else:
            # ... or flagged: it guarantees less than the correlated optimum, by exactly product_loss
            assert (H @ prod.team_mixture).min() == pytest.approx(lower - prod.product_loss, abs=1e-9)
            assert prod.max_exploitability > 0.0


def test_stage_solver_refuses_non_shared_rewards_and_bad_input():
    g = two_player_game()
    r = g.reward.copy()
    r[1] = 1 - r[1]
    bad = TabularMGSPA(reward=r, transition=g.transition, perturbation=g.perturbation, allowed=g.allowed,
                       action_sizes=(2, 2), perturbation_sizes=(2, 2))
    with pytest.raises(ValueError, match="shared reward"):
        StageGameSolver(bad)
    with pytest.raises(ValueError, match="formulation"):
        StageGameSolver(g, formulation="nash")
    with pytest.raises(ValueError, match="q must have shape"):
        StageGameSolver(g).solve(np.zeros((2, 4)))


# ---- the fixed point: 50, not 100 --------------------------------------------------------------
def test_robust_value_is_50_and_a_state_aware_solver_would_find_100():
    g = two_player_game()
    v, sol, _ = robust_value_iteration(g, tol=1e-7)
    assert np.abs(v - 50.0).max() < 1e-3
    ex = exploitability(g, sol.agent_policies, sol.adversary_policies)
    assert max(ex["per_state"].values()) < 1e-6  # an exact robust equilibrium of the real game
    assert np.abs(ex["value"] - 50.0).max() < 1e-6
    # the paper's per-state EFG on its own lets the team strategy depend on the true state: 100
    v_trap, trap, _ = robust_value_iteration(g, formulation="per_state", tol=1e-7)
    assert np.abs(v_trap - 100.0).max() < 1e-3
    assert not np.allclose(trap.team_table[0], trap.team_table[1])  # it conditions on the true state


def test_no_adversary_power_recovers_the_unperturbed_value():
    g = two_player_game(epsilon=0.0)
    v, sol, _ = robust_value_iteration(g, tol=1e-7)
    assert np.abs(v - 100.0).max() < 1e-3
    for rho in sol.adversary_policies:
        assert np.allclose(rho[:, 0], 1.0)  # only b = 0 is allowed
    ex = exploitability(g, sol.agent_policies, sol.adversary_policies)
    assert max(ex["per_state"].values()) < 1e-6


def test_weighted_formulation_trades_states():
    # evidence for the docs: a fixed prior over true states picks constant (state-trading) policies
    g = two_player_game()
    v = np.array([50.3, 50.0])  # continuation values slightly off symmetric, as during learning
    q = g.reward[0] + g.gamma * g.transition @ v
    sol = StageGameSolver(g, formulation="weighted").solve(q)
    ex = exploitability(g, sol.agent_policies, sol.adversary_policies)
    assert min(ex["value"][0]) < 10.0 and max(ex["per_state"].values()) > 10.0
    good = StageGameSolver(g).solve(q)
    assert min(exploitability(g, good.agent_policies, good.adversary_policies)["value"][0]) > 45.0


# ---- the learner -------------------------------------------------------------------------------
def test_rmaq_short_run_is_seeded_certified_and_logs():
    g = two_player_game()
    records = []
    a = RMAQ(g, seed=3, log_fn=records.append).run(300)
    b = RMAQ(g, seed=3).run(300)
    assert np.array_equal(a.q, b.q)
    assert a.max_stage_gap < 1e-8
    assert len(records) == 12 and records[-1]["step"] == 300
    assert {"episode", "q_value", "episode_reward", "max_stage_gap"} <= set(records[0])
    # Q-derived values and the exact value of the learned policy are different numbers
    assert a.q_value.max() < 10.0 < a.policy_value.min()
    # every (s, a, b) gets visited (exploration)
    learner = RMAQ(g, seed=0)
    learner.run(1500)
    assert learner.visits.min() >= 1 and learner.visits.sum() == 1500


def test_rmaq_bad_arguments():
    g = two_player_game()
    for kw, match in [(dict(lr=0.0), "lr"), (dict(explore=1.5), "explore"), (dict(episode_length=0), "episode_length")]:
        with pytest.raises(ValueError, match=match):
            RMAQ(g, **kw)
    with pytest.raises(ValueError, match="steps"):
        RMAQ(g).run(0)


@pytest.mark.slow
def test_rmaq_paper_settings_policy_value_is_50():
    # the paper's Table: total discounted reward of the learned policies vs ṽ* = 50 (7500 steps)
    g = two_player_game()
    for seed in (0, 1, 2):
        res = RMAQ(g, seed=seed).run(7500)
        assert np.abs(res.policy_value - 50.0).max() < 0.5, (seed, res.policy_value)
        assert res.max_stage_gap < 1e-8
        assert res.q_value.max() < 30.0  # the Q-values are still far from 50 (docs/rmaq.md)
        assert np.allclose(res.stage.team_table, res.stage.team_table[:1])


# ---- CLI ---------------------------------------------------------------------------------------
def test_cli_json_and_mcap(tmp_path, capsys):
    from torchrl_mgspa.cli import main
    from torchrl_mgspa.loggers import read_mcap

    rc = main(["rmaq", "--steps", "100", "--json", "--seed", "1", "--out", str(tmp_path / "run")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("policy_value", "q_value", "exploitability", "policies", "steps", "wall_seconds"):
        assert key in out
    assert set(out["policy_value"]) == {"agent_0", "agent_1"} and set(out["policy_value"]["agent_0"]) == {"s0", "s1"}
    assert set(out["exploitability"]) == {"agent_0", "agent_1", "adversary_0", "adversary_1"}
    assert out["steps"] == 100
    run = read_mcap(tmp_path / "run")
    recs = run.records("/rmaq/episode")
    assert len(recs) == 4 and recs[-1]["step"] == 100


def test_cli_epsilon_zero_and_errors(capsys):
    from torchrl_mgspa.cli import main

    assert main(["rmaq", "--steps", "50", "--epsilon", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("adversary_0", "adversary_1"):
        for probs in out["policies"][k].values():
            assert probs == [1.0, 0.0]
    for argv, match in [(["--lr", "0"], "--lr"), (["--gamma", "1"], "--gamma"), (["--steps", "0"], "--steps"),
                        (["--epsilon", "-1"], "--epsilon")]:
        assert main(["rmaq", *argv]) == 2
        assert match in capsys.readouterr().err
