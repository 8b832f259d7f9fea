"""Exact evaluation of joint policies in a finite MG-SPA, best responses and exploitability.

* :func:`evaluate_policy`: ``v^{π,ρ}`` by one linear solve ``(I − γ P_d) v = r_d``.
* :func:`adversary_best_response`: adversary ĩ sees the true state, so against fixed agents and other
  adversaries it faces an MDP; solved exactly by policy iteration (minimising agent i's value).
* :func:`agent_best_response`: agent i only sees its perturbed state; against fixed others it faces a
  POMDP restricted to observation-based (memoryless) policies. All ``|A^i|^{|S|}`` deterministic ones
  are enumerated and evaluated exactly (batched linear solves). In a POMDP the best memoryless policy
  can be stochastic, so this gain is a LOWER bound on the best stochastic deviation; the docs say so.
* :func:`exploitability`: both, per player, as ``max_s [v_dev(s) − v(s)]`` (the paper's RE inequality
  holds in every state), plus the gain from the initial distribution.
* :func:`attacked_returns`: expected accumulated and discounted reward over a finite horizon,
  by propagating the state distribution (exact, no sampling).

Team policies are tables ``T[o, a] = P(a | joint observation o)`` (``o`` ravelled over ``S^N``), or
``(S, O, |A|)`` for a table that also depends on the true state (only the ``"per_state"`` stage
formulation produces those; they are not MG-SPA policies).
"""

from __future__ import annotations

import numpy as np

from torchrl_mgspa.envs.tabular import TabularMGSPA
from torchrl_mgspa.rmaq.stage import _obs_joint, joint_adversary, product_team_table

__all__ = [
    "evaluate_policy",
    "adversary_best_response",
    "agent_best_response",
    "exploitability",
    "attacked_returns",
    "induced_chain",
]


def _team_sb(game: TabularMGSPA, team_table: np.ndarray) -> np.ndarray:
    """``(..., S, B, A)``: the team's action distribution at every true state and joint perturbation."""
    T = np.asarray(team_table, dtype=float)
    oj = _obs_joint(game)  # (S, B)
    if T.ndim >= 3 and T.shape[-3] == game.num_states and T.shape[-2] == game.num_states**game.num_agents:
        s_idx = np.arange(game.num_states)[:, None]
        return T[..., s_idx, oj, :]
    return T[..., oj, :]


def induced_chain(game: TabularMGSPA, team_table: np.ndarray, rho_joint: np.ndarray):
    """``(r_d (..., N, S), P_d (..., S, S))`` of a joint policy (leading dims batch team tables)."""
    Tsb = _team_sb(game, team_table)  # (..., S, B, A)
    w = rho_joint[:, :, None] * Tsb  # (..., S, B, A)
    r_d = np.einsum("...sba,isab->...is", w, game.reward)
    P_d = np.einsum("...sba,sabt->...st", w, game.transition)
    return r_d, P_d


def evaluate_policy(game: TabularMGSPA, team_table: np.ndarray, rho_joint: np.ndarray) -> np.ndarray:
    """Exact ``v^{π,ρ,i}(s)``, shape ``(..., N, S)``.

    Examples:
        >>> from torchrl_mgspa.envs.tabular import two_player_game
        >>> g = two_player_game()
        >>> uniform = [np.full((2, 2), 0.5)] * 2
        >>> v = evaluate_policy(g, product_team_table(g, uniform), joint_adversary(g, uniform))
        >>> np.round(v, 9).tolist()
        [[50.0, 50.0], [50.0, 50.0]]
    """
    r_d, P_d = induced_chain(game, team_table, rho_joint)
    n_s = game.num_states
    A = np.eye(n_s) - game.gamma * P_d
    return np.linalg.solve(A, np.swapaxes(r_d, -1, -2)).swapaxes(-1, -2)


def adversary_best_response(
    game: TabularMGSPA, agent_policies: list, adversary_policies: list, i: int, *, max_iter: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """Adversary ``ĩ``'s exact best response (policy iteration): ``(v_i under it (S,), deterministic b (S,))``."""
    n_s, nb = game.num_states, game.perturbation_sizes[i]
    T = product_team_table(game, agent_policies)
    jb = game.joint_perturbation_index
    Tsb = _team_sb(game, T)  # (S, B, A)
    r_b = np.zeros((nb, n_s))
    P_b = np.zeros((nb, n_s, n_s))
    for b in range(nb):
        pols = list(adversary_policies)
        det = np.zeros((n_s, nb))
        det[:, b] = 1.0
        pols[i] = det
        rho = joint_adversary(game, pols)
        w = rho[:, :, None] * Tsb
        r_b[b] = np.einsum("sba,sab->s", w, game.reward[i])
        P_b[b] = np.einsum("sba,sabt->st", w, game.transition)
    allowed = game.allowed[i].T  # (nb, S)
    policy = np.argmax(allowed, axis=0)  # some allowed b per state
    for _ in range(max_iter):
        r = r_b[policy, np.arange(n_s)]
        P = P_b[policy, np.arange(n_s)]
        v = np.linalg.solve(np.eye(n_s) - game.gamma * P, r)
        qb = r_b + game.gamma * P_b @ v  # (nb, S)
        qb = np.where(allowed, qb, np.inf)
        improve = qb.min(0) < qb[policy, np.arange(n_s)] - 1e-12 * max(1.0, np.abs(v).max())
        if not improve.any():
            return v, policy
        policy = np.where(improve, qb.argmin(0), policy)
    raise RuntimeError("adversary best response: policy iteration did not converge")


def agent_best_response(game: TabularMGSPA, agent_policies: list, adversary_policies: list, i: int):
    """Agent ``i``'s best deterministic observation-based deviation.

    Returns ``(values (K_i, S) of every deterministic policy, the policies (K_i, S_obs) of actions)``.
    """
    n_s, na = game.num_states, game.action_sizes[i]
    D = np.stack(np.unravel_index(np.arange(na**n_s), (na,) * n_s), axis=1)  # (K_i, S_obs)
    onehots = np.eye(na)[D]  # (K_i, S_obs, na)
    tables = []
    for d in onehots:
        pols = list(agent_policies)
        pols[i] = d
        tables.append(product_team_table(game, pols))
    tables = np.stack(tables)  # (K_i, O, A)
    rho = joint_adversary(game, adversary_policies)
    v = evaluate_policy(game, tables, rho)  # (K_i, N, S)
    return v[:, i], D


def exploitability(game: TabularMGSPA, agent_policies: list, adversary_policies: list) -> dict:
    """Best-response gains of every player in the real MG-SPA.

    Returns a dict with ``"per_state"`` (player -> ``max_s [gain(s)]``, the RE inequality in every
    state), ``"initial"`` (player -> gain in ``E_{s~initial} v(s)``) and ``"value"`` ((N, S) values).
    Agents' deviations are their deterministic observation-based policies (a lower bound, see module).
    """
    T = product_team_table(game, agent_policies)
    rho = joint_adversary(game, adversary_policies)
    v = evaluate_policy(game, T, rho)
    per_state, initial = {}, {}
    mu = game.initial
    for i in range(game.num_agents):
        vals, _ = agent_best_response(game, agent_policies, adversary_policies, i)
        per_state[f"agent_{i}"] = float(max(0.0, (vals - v[i][None]).max()))
        initial[f"agent_{i}"] = float(max(0.0, (vals @ mu).max() - v[i] @ mu))
    for i in range(game.num_agents):
        vb, _ = adversary_best_response(game, agent_policies, adversary_policies, i)
        per_state[f"adversary_{i}"] = float(max(0.0, (v[i] - vb).max()))
        initial[f"adversary_{i}"] = float(max(0.0, v[i] @ mu - vb @ mu))
    return {"per_state": per_state, "initial": initial, "value": v}


def attacked_returns(
    game: TabularMGSPA, team_table: np.ndarray, rho_joint: np.ndarray, *, steps: int, initial: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Expected ``(accumulated, discounted)`` reward per agent over ``steps`` steps (exact).

    Examples:
        >>> from torchrl_mgspa.envs.tabular import two_player_game
        >>> g = two_player_game()
        >>> uniform = [np.full((2, 2), 0.5)] * 2
        >>> acc, disc = attacked_returns(g, product_team_table(g, uniform), joint_adversary(g, uniform), steps=10)
        >>> acc.tolist()
        [5.0, 5.0]
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    r_d, P_d = induced_chain(game, team_table, rho_joint)
    d = game.initial.copy() if initial is None else np.asarray(initial, dtype=float)
    acc = np.zeros(game.num_agents)
    disc = np.zeros(game.num_agents)
    g = 1.0
    for _ in range(steps):
        step = r_d @ d
        acc += step
        disc += g * step
        g *= game.gamma
        d = d @ P_d
    return acc, disc
