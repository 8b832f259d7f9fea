"""RMAQ: the observation-based stage-game solver, exact evaluation, best responses, the learner, the CLI."""

import json

import numpy as np
import pytest
from scipy.optimize import linprog

from torchrl_mgspa.envs.tabular import TabularMGSPA, two_player_game
from torchrl_mgspa.rmaq import (
    PAPER_SETTINGS,
    RMAQ,
    MatrixGameSolver,
    StageGameSolver,
    attacked_returns,
    certified_agent_best_response,
    evaluate_policy,
    exploitability,
    joint_adversary,
    product_team_table,
    robust_value_iteration,
    solve_matrix_game,
)

UNIFORM = [np.full((2, 2), 0.5), np.full((2, 2), 0.5)]
PAPER = {k: v for k, v in PAPER_SETTINGS.items() if k != "steps"}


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
    # an agent deviation cannot beat 100: none is found, and the certified bound is within its tol
    for k in ("agent_0", "agent_1"):
        assert ex["per_state_lower"][k] < 1e-9 and ex["per_state"][k] <= ex["tol"]


def test_agent_best_response_finds_a_profitable_deviation():
    g = two_player_game()
    # player 1 always plays 1, player 2 always plays 1, nobody perturbs: stuck in s1 with no reward
    const = [_det([1, 1]), _det([1, 1])]
    no_attack = [np.array([[1.0, 0.0], [1.0, 0.0]])] * 2
    ex = exploitability(g, const, no_attack)
    assert ex["value"][0, 1] == pytest.approx(0.0, abs=1e-9)
    assert ex["per_state_lower"]["agent_1"] == pytest.approx(100.0, abs=1e-6)  # switch to pi*_1's reaction
    assert 0 <= ex["per_state"]["agent_1"] - ex["per_state_lower"]["agent_1"] <= ex["tol"]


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
    # a robust equilibrium of the real game up to a stochastic agent deviation worth ~1.3e-3 of 50
    # (test_uniform_re_is_certified_by_one_box_and_the_fixed_point_has_a_small_stochastic_gain)
    assert max(ex["per_state"].values()) < 2e-3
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
    assert max(ex["per_state_lower"].values()) < 1e-6 and max(ex["per_state"].values()) <= ex["tol"] + 1e-6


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
    a = RMAQ(g, seed=3, log_fn=records.append, **PAPER).run(300)
    b = RMAQ(g, seed=3, **PAPER).run(300)
    assert np.array_equal(a.q, b.q)
    assert a.max_stage_gap < 1e-8
    assert len(records) == 12 and records[-1]["step"] == 300
    assert {"episode", "q_value", "episode_reward", "max_stage_gap"} <= set(records[0])
    # Q-derived values and the exact value of the learned policy are different numbers
    assert a.q_value.max() < 10.0 < a.policy_value.min()
    # every (s, a, b) gets visited (exploration), uniform and balanced
    learner = RMAQ(g, seed=0, **PAPER)
    learner.run(1500)
    assert learner.visits.min() >= 1 and learner.visits.sum() == 1500
    balanced = RMAQ(g, seed=0)
    balanced.run(1500)
    assert balanced.visits.sum() == 1500
    for s in range(2):  # least-visited first: a state's entries stay within one visit of each other
        assert np.ptp(balanced.visits[s]) <= 1


def test_rmaq_bad_arguments():
    g = two_player_game()
    for kw, match in [(dict(lr=0.0), "lr"), (dict(explore=1.5), "explore"), (dict(episode_length=0), "episode_length"),
                      (dict(step_size="adam"), "step_size"), (dict(exploration="greedy"), "exploration"),
                      (dict(step_size="polynomial", omega=0.5), "omega"), (dict(omega=0.0), "omega")]:
        with pytest.raises(ValueError, match=match):
            RMAQ(g, **kw)
    with pytest.raises(ValueError, match="steps"):
        RMAQ(g).run(0)
    with pytest.raises(ValueError, match="check_every"):
        RMAQ(g).run(10, target_exploitability=0.1, check_every=0)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="target_exploitability"):
            RMAQ(g).run(10, target_exploitability=bad)
    with pytest.raises(ValueError, match="per_state"):
        RMAQ(g, formulation="per_state").run(10, target_exploitability=0.1)


def test_step_sizes_follow_their_schedules():
    g = two_player_game(gamma=0.9)
    resc = RMAQ(g)
    assert resc._alpha(1) == 1.0  # the first visit takes the target as it is
    assert resc._alpha(11) == pytest.approx(1 / (1 + 0.1 * 10))
    poly = RMAQ(g, step_size="polynomial", omega=0.8)
    assert poly._alpha(32) == pytest.approx(32**-0.8)
    assert RMAQ(g, **PAPER)._alpha(1000) == 0.1
    assert RMAQ(g, **PAPER).schedule()["paper_settings"] and not resc.schedule()["paper_settings"]
    # an update with n visits moves the entry by exactly alpha(n) of the way to the target
    learner = RMAQ(two_player_game(), seed=5)
    learner.run(1)
    (s, a, b), = np.argwhere(learner.visits == 1)
    assert learner.q[0, s, a, b] == pytest.approx(two_player_game().reward[0, s, a, b])  # q was 0, target r + γ·0


@pytest.mark.slow
@pytest.mark.timeout(1800)  # ~90 s of CPU; the 300 s default is exceeded on a shared 2-core machine
def test_rmaq_paper_settings_policy_value_is_50():
    # the paper's Table: total discounted reward of the learned policies vs ṽ* = 50 (7500 steps)
    g = two_player_game()
    for seed in (0, 1, 2):
        res = RMAQ(g, seed=seed, **PAPER).run(7500)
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
                        (["--epsilon", "-1"], "--epsilon"), (["--gamma", "abc"], "--gamma must be a number in [0, 1)"),
                        (["--steps", "1.5"], "--steps must be an integer in [1, 1000000]"),
                        (["--seed", "-1"], "--seed must be an integer in [0, 4294967295]"),
                        (["--steps", "100000000000000000000"], "--steps must be an integer in [1, 1000000]"),
                        (["--target-exploitability", "-0.5"], "--target-exploitability"),
                        (["--omega", "0.5", "--step-size", "polynomial"], "--omega"),
                        (["--step-size", "adam"], "--step-size must be one of"),
                        (["--formulation", "nash"], "--formulation must be one of"),
                        (["--paper", "--steps", "100"], "--paper fixes --steps"),
                        (["--formulation", "per_state"], "--target-exploitability none")]:
        assert main(["rmaq", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1, (argv, err)
    # what argparse refuses itself (a flag without its value) is one line too
    with pytest.raises(SystemExit) as exc:
        main(["rmaq", "--steps"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--steps" in err and len(err.strip().splitlines()) == 1


def test_cli_stopping_rule(capsys):
    from torchrl_mgspa.cli import main

    assert main(["rmaq", "--gamma", "0.9", "--json", "--check-every", "500"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["settings"] == "default" and out["target_reached"] and out["steps"] % 500 == 0
    assert out["max_exploitability"] <= out["target_exploitability"] == 0.1
    assert "stochastic" in out["exploitability_searched"]["agents"]
    assert set(out["exploitability_lower"]) == set(out["exploitability"])


@pytest.mark.slow
@pytest.mark.timeout(1800)  # ~25 s of CPU, several times that in wall time on a loaded machine
def test_cli_paper_flag(capsys):
    from torchrl_mgspa.cli import main

    assert main(["rmaq", "--paper", "--gamma", "0.9", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["settings"] == "paper" and out["steps"] == 7500 and out["lr"] == 0.1
    assert out["schedule"]["paper_settings"] and out["target_exploitability"] is None


# ---- certified stochastic best responses -------------------------------------------------------
def _aliased_pomdp(gamma=0.9):
    """One agent, two states its adversary makes look alike; the best memoryless policy is stochastic.

    s0: action 0 moves to s1, action 1 stays (no reward); s1: action 1 earns 1 and moves to s0,
    action 0 stays. Always 0 is stuck in s1, always 1 is stuck in s0 after one reward.
    """
    r = np.zeros((1, 2, 2, 2))
    p = np.zeros((2, 2, 2, 2))
    r[0, 1, 1, :] = 1.0
    p[0, 0, :, 1] = p[0, 1, :, 0] = 1.0
    p[1, 1, :, 0] = p[1, 0, :, 1] = 1.0
    flip = np.array([[0, 1], [1, 0]])
    g = TabularMGSPA(reward=r, transition=p, perturbation=(flip,), action_sizes=(2,), perturbation_sizes=(2,), gamma=gamma)
    alias = [np.array([[0.0, 1.0], [1.0, 0.0]])]  # s0 shown as s1, s1 shown as s1: the agent always sees s1
    return g, alias


def _aliased_value(gamma, q):
    """Closed form of the aliased POMDP's values when the agent plays action 1 with probability q."""
    # v0 = γ((1 − q) v1 + q v0); v1 = q (1 + γ v0) + (1 − q) γ v1
    a = gamma * (1 - q) / (1 - gamma * q)  # v0 = a v1
    v1 = q / (1 - gamma * (1 - q) - q * gamma * a)
    return np.array([a * v1, v1])


def test_certified_best_response_finds_the_stochastic_optimum_of_an_aliased_pomdp():
    from scipy.optimize import minimize_scalar

    gamma = 0.9
    g, alias = _aliased_pomdp(gamma)
    stuck = [np.array([[1.0, 0.0], [1.0, 0.0]])]  # always action 0: value 0 in both states
    v = evaluate_policy(g, product_team_table(g, stuck), joint_adversary(g, alias))[0]
    assert np.abs(v).max() < 1e-12
    # independent optimum of max_s v_q(s): the closed form, maximised by a dense grid then polished
    grid = np.linspace(0, 1, 20001)
    vals = np.array([_aliased_value(gamma, q) for q in grid]).max(1)
    q0 = grid[vals.argmax()]
    opt = minimize_scalar(lambda q: -_aliased_value(gamma, q).max(), bounds=(max(0, q0 - 1e-3), min(1, q0 + 1e-3)),
                          method="bounded", options={"xatol": 1e-12})
    best = -opt.fun
    assert 0.05 < opt.x < 0.95  # the optimum is stochastic ...
    det = exploitability(g, stuck, alias, agent_deviations="deterministic")["per_state"]["agent_0"]
    assert det < best - 0.1  # ... and strictly better than every deterministic policy
    br = certified_agent_best_response(g, stuck, alias, 0, baseline=v, tol=1e-7)
    assert br.complete
    assert best - 1e-7 - 1e-9 <= br.lower <= best + 1e-9  # attains the optimum (to tol) ...
    assert br.upper >= best - 1e-12 and br.upper - br.lower <= 1e-7  # ... and certifies it
    # the returned policy attains the reported lower value (evaluated exactly, another code path)
    dev = evaluate_policy(g, product_team_table(g, [br.policy]), joint_adversary(g, alias))[0]
    assert (dev - v).max() == pytest.approx(br.lower, abs=1e-12)
    assert br.policy[1, 1] == pytest.approx(opt.x, abs=1e-3)  # only the observation it sees matters
    ex = exploitability(g, stuck, alias)
    assert best - ex["tol"] - 1e-9 <= ex["per_state_lower"]["agent_0"] <= ex["per_state"]["agent_0"] <= best + ex["tol"] + 1e-9
    assert "stochastic" in ex["searched"]["agents"]


def test_certified_best_response_bounds_every_policy_on_the_two_player_game():
    # learned-like, slightly biased policies (as after the paper's 7500 steps): the best deviation of
    # agent 0 is stochastic; a brute-force grid over its policy never beats the certified bound
    g = two_player_game()
    pis = [np.array([[0.5164, 0.4836], [0.5294, 0.4706]]), np.array([[1.0, 0.0], [1.0, 0.0]])]
    rhos = [np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 1.0]])]
    rho = joint_adversary(g, rhos)
    v = evaluate_policy(g, product_team_table(g, pis), rho)[0]
    br = certified_agent_best_response(g, pis, rhos, 0, baseline=v, tol=1e-5)
    xs = np.linspace(0, 1, 201)
    tables = []
    for x0 in xs:
        for x1 in xs:
            tables.append(product_team_table(g, [np.array([[1 - x0, x0], [1 - x1, x1]]), pis[1]]))
    grid = (evaluate_policy(g, np.stack(tables), rho)[:, 0] - v[None]).max(1)
    assert grid.max() <= br.upper + 1e-9
    assert br.lower >= grid.max() - 1e-5
    det = exploitability(g, pis, rhos, agent_deviations="deterministic")["per_state"]["agent_0"]
    assert br.lower > det + 0.05  # the deterministic search under-reports (issue 20: 0 vs ~0.2)


def test_certified_best_response_three_actions_against_sampled_policies():
    rng = np.random.default_rng(7)
    g = _random_game(rng, 1, 3, na=3, nb=2, gamma=0.8)
    adv = [rng.dirichlet(np.ones(2), size=3)]
    pol = [rng.dirichlet(np.ones(3), size=3)]
    rho = joint_adversary(g, adv)
    v = evaluate_policy(g, product_team_table(g, pol), rho)[0]
    br = certified_agent_best_response(g, pol, adv, 0, baseline=v, tol=1e-6)
    assert br.complete and br.upper - br.lower <= 1e-6
    samples = rng.dirichlet(np.full(3, 0.3), size=(4000, 3))
    vals = evaluate_policy(g, np.stack([product_team_table(g, [x]) for x in samples]), rho)[:, 0]
    assert (vals - v[None]).max(1).max() <= br.upper + 1e-9
    assert np.allclose(br.policy.sum(1), 1.0) and br.policy.min() >= 0


def test_uniform_re_is_certified_by_one_box_and_the_fixed_point_has_a_small_stochastic_gain():
    g = two_player_game()
    v = evaluate_policy(g, product_team_table(g, UNIFORM), joint_adversary(g, UNIFORM))[0]
    br = certified_agent_best_response(g, UNIFORM, UNIFORM, 0, baseline=v)
    assert br.boxes == 1 and br.upper < 1e-9  # the value is flat in agent 0's policy
    # robust value iteration's stage equilibrium (one agent reacts, the other is uniform) is
    # unexploitable by deterministic deviations, but a stochastic one gains ~1.3e-3 (docs/rmaq.md)
    _, sol, _ = robust_value_iteration(g, tol=1e-7)
    det = exploitability(g, sol.agent_policies, sol.adversary_policies, agent_deviations="deterministic")
    sto = exploitability(g, sol.agent_policies, sol.adversary_policies)
    assert max(det["per_state"].values()) < 1e-9
    assert 1e-3 < max(sto["per_state_lower"].values()) <= max(sto["per_state"].values()) < 2e-3


# ---- the stopping rule -------------------------------------------------------------------------
def test_stopping_rule_stops_at_the_first_check_that_meets_the_target():
    g = two_player_game(gamma=0.9)
    res = RMAQ(g, seed=0).run(20000, target_exploitability=0.05, check_every=500)
    assert res.target_reached and res.steps < 20000 and res.steps % 500 == 0
    assert [c["step"] for c in res.checks] == list(range(500, res.steps + 1, 500))
    assert all(c["max_exploitability"] > 0.05 for c in res.checks[:-1])
    # what is returned is exactly the policy that met the target: re-measured independently
    ex = exploitability(g, res.stage.agent_policies, res.stage.adversary_policies)
    assert max(ex["per_state"].values()) <= 0.05
    assert max(ex["per_state"].values()) == pytest.approx(res.checks[-1]["max_exploitability"], abs=1e-9)
    assert np.allclose(ex["value"], res.policy_value)
    # seeded: the same run again gives the same Q-table and stop
    again = RMAQ(g, seed=0).run(20000, target_exploitability=0.05, check_every=500)
    assert again.steps == res.steps and np.array_equal(again.q, res.q)


def test_stopping_rule_runs_the_whole_budget_when_the_target_is_not_met():
    g = two_player_game(gamma=0.9)
    res = RMAQ(g, seed=1).run(600, target_exploitability=0.0, check_every=200)
    assert not res.target_reached and res.steps == 600
    assert [c["step"] for c in res.checks] == [200, 400, 600]  # the last one is the final evaluation
    d = res.to_dict(g)
    assert d["target_exploitability"] == 0.0 and d["target_reached"] is False
    assert d["max_exploitability"] == pytest.approx(max(d["exploitability"].values()))
    no_rule = RMAQ(g, seed=1).run(600)
    assert no_rule.checks == [] and not no_rule.target_reached


@pytest.mark.slow
@pytest.mark.timeout(1800)  # seed 0 at γ 0.99 stops at 16k steps, ~60 s of CPU
@pytest.mark.parametrize("gamma,epsilon,value", [(0.99, 1.0, 50.0), (0.9, 1.0, 5.0), (0.99, 0.0, 100.0)])
def test_default_schedule_returns_a_robust_equilibrium(gamma, epsilon, value):
    # issue 20's done-when, for one seed per setting (docs/rmaq.md has seeds 0-4)
    g = two_player_game(gamma=gamma, epsilon=epsilon)
    res = RMAQ(g, seed=0).run(200_000, target_exploitability=0.1)
    assert res.target_reached
    assert np.abs(res.policy_value - value).max() <= 0.005 * value
    assert max(res.exploitability["per_state"].values()) <= 0.1
