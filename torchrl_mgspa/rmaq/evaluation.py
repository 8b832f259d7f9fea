"""Exact evaluation of joint policies in a finite MG-SPA, best responses and exploitability.

* :func:`evaluate_policy`: ``v^{π,ρ}`` by one linear solve ``(I − γ P_d) v = r_d``.
* :func:`adversary_best_response`: adversary ĩ sees the true state, so against fixed agents and other
  adversaries it faces an MDP; solved exactly by policy iteration (minimising agent i's value). A
  deterministic policy is optimal in an MDP, so this covers every stochastic adversary policy too.
* :func:`agent_best_response`: agent i's best DETERMINISTIC observation-based deviation (all
  ``|A^i|^{|S|}`` enumerated and evaluated exactly). Agent i only sees its perturbed state, so it
  faces a POMDP restricted to memoryless policies, where the best policy can be stochastic: this is a
  lower bound only.
* :func:`certified_agent_best_response`: agent i's best STOCHASTIC memoryless observation-based
  deviation ``π^i(a^i | s̃^i)`` (any point of the product of simplices), by branch and bound with a
  certified upper bound (see the function); returns a policy that attains the lower end and an upper
  bound within ``tol`` of it.
* :func:`exploitability`: both, per player, as ``max_s [v_dev(s) − v(s)]`` (the paper's RE inequality
  holds in every state), plus the gain from the initial distribution.
* :func:`attacked_returns`: expected accumulated and discounted reward over a finite horizon,
  by propagating the state distribution (exact, no sampling).

Team policies are tables ``T[o, a] = P(a | joint observation o)`` (``o`` ravelled over ``S^N``), or
``(S, O, |A|)`` for a table that also depends on the true state (only the ``"per_state"`` stage
formulation produces those; they are not MG-SPA policies).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchrl_mgspa.envs.tabular import TabularMGSPA
from torchrl_mgspa.rmaq.stage import _obs_joint, joint_adversary, product_team_table

__all__ = [
    "evaluate_policy",
    "adversary_best_response",
    "agent_best_response",
    "AgentBestResponse",
    "certified_agent_best_response",
    "exploitability",
    "SEARCHED",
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


def agent_linear_model(game: TabularMGSPA, agent_policies: list, adversary_policies: list, i: int):
    """``(R (S, S_obs, |A^i|), P (S, S', S_obs, |A^i|))`` with ``r_θ = R·θ`` and ``P_θ = P·θ``.

    With every other player fixed, agent i's reward and transition kernels are LINEAR in its policy
    table ``θ[o, a^i] = π^i(a^i | s̃^i = o)``: each ``(s, b)`` term carries exactly one factor of θ.
    """
    n_s, na = game.num_states, game.action_sizes[i]
    pols = list(agent_policies)
    pols[i] = np.ones((n_s, na))  # the product of the OTHER agents only
    others = product_team_table(game, pols)  # (O, A)
    rho = joint_adversary(game, adversary_policies)  # (S, B)
    W = rho[:, :, None] * others[_obs_joint(game)]  # (S, B, A)
    E_o = np.eye(n_s)[game.observations()[:, :, i]]  # (S, B, S_obs): agent i's observation
    E_a = np.eye(na)[game.joint_action_index[:, i]]  # (A, A^i): agent i's component of a
    R = np.einsum("sba,sab,sbo,ac->soc", W, game.reward[i], E_o, E_a)
    P = np.einsum("sba,sabt,sbo,ac->stoc", W, game.transition, E_o, E_a)
    return R, P


def _simplex_linmax(g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``max Σ g·θ`` over ``lo <= θ <= hi`` with ``Σ_a θ[..., o, a] = 1`` for every ``o`` (exact: greedy).

    Separable over ``o``; within one ``o`` it is a fractional knapsack: start at ``lo`` and pour the
    remaining mass into the coordinates in decreasing ``g`` up to their ``hi``.
    """
    g, lo, hi = np.broadcast_arrays(g, lo, hi)
    base = (g * lo).sum(-1)
    mass = 1.0 - lo.sum(-1, keepdims=True)
    order = np.argsort(-g, axis=-1, kind="stable")
    gs = np.take_along_axis(g, order, -1)
    cap = np.take_along_axis(hi - lo, order, -1)
    poured = np.clip(mass - (np.cumsum(cap, -1) - cap), 0.0, cap)
    return (base + (gs * poured).sum(-1)).sum(-1)


def _tighten(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # the simplex constraint implies tighter bounds on the other coordinates of the same observation
    slo, shi = lo.sum(-1, keepdims=True), hi.sum(-1, keepdims=True)
    return np.maximum(lo, 1.0 - (shi - hi)), np.minimum(hi, 1.0 - (slo - lo))


def _feasible_point(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A point of ``[lo, hi] ∩ simplices`` (``lo`` plus the missing mass spread by width)."""
    w = hi - lo
    sw = w.sum(-1, keepdims=True)
    frac = np.divide(w, sw, out=np.zeros_like(w), where=sw > 0)
    return lo + (1.0 - lo.sum(-1, keepdims=True)) * frac


@dataclass(frozen=True)
class AgentBestResponse:
    """Result of :func:`certified_agent_best_response`.

    Attributes:
        lower: the objective attained by :attr:`policy` (an exact evaluation).
        upper: a certified upper bound on the objective over EVERY stochastic memoryless policy
            (``upper − lower <= tol`` when :attr:`complete`).
        policy: ``(S_obs, |A^i|)`` the best policy found.
        boxes: boxes of the policy space evaluated.
        complete: False when ``max_boxes`` stopped the search (``upper`` is still a valid bound).
    """

    lower: float
    upper: float
    policy: np.ndarray
    boxes: int
    complete: bool


def certified_agent_best_response(
    game: TabularMGSPA,
    agent_policies: list,
    adversary_policies: list,
    i: int,
    *,
    weights: np.ndarray | None = None,
    baseline: np.ndarray | None = None,
    tol: float = 1e-6,
    max_boxes: int = 2_000_000,
    chunk: int = 4096,
) -> AgentBestResponse:
    """Agent i's best stochastic memoryless deviation, certified by branch and bound.

    Maximises ``F(θ) = max_k [w_k · v_θ − baseline_k]`` over every policy table ``θ`` of agent i
    (``θ[o] ∈`` the simplex over ``A^i`` for every observation ``o``), where ``v_θ`` is agent i's exact
    value with everybody else fixed. Defaults: ``w = I`` and ``baseline = v`` of the current policies,
    i.e. ``max_s [v_dev(s) − v(s)]``.

    Why a search: the agent faces a POMDP and memoryless policies; ``v_θ = (I − γP_θ)^{-1} R θ`` is a
    rational function of θ whose maximum may be interior (a stochastic policy), so vertices do not
    suffice. Bound on a box ``X`` of θ around a feasible point ``c``, with ``d = θ − c``:
    ``v_θ − v_c = (I − γP_θ)^{-1} J d`` (``J d = R d + γ (P d) v_c``, linear in d), and
    ``(I − γP_θ)^{-1} = M_c + γ M_θ (P d) M_c``; with ``u = M_c J d`` (the exact first-order term),
    ``|((P d) u)(s')| <= ½ ||(P d)(s', ·)||₁ · span(u)`` because rows of ``P d`` sum to 0, and every
    row of ``M_θ`` sums to ``1/(1 − γ)``. So ``w·(v_θ − v_c) <= max_X w·u + |w|₁ γ/(1−γ) · ½ max_s'
    Σ_j |d_j| ||P_j(s', ·)||₁ · max_X span(u)``, each max over ``X`` solved exactly (a fractional
    knapsack per observation). The bound is second order in the box width, so boxes around an interior
    optimum are pruned fast; a flat ``F`` (e.g. the uniform RE) is certified by the root box alone.
    Boxes whose bound is within ``tol`` of the incumbent are dropped; the incumbent starts at the best
    deterministic policy (all of them are evaluated when there are at most 4096).

    The bound is exact arithmetic up to float64 rounding (about 1e-12 relative here).

    Examples:
        >>> from torchrl_mgspa.envs.tabular import two_player_game
        >>> g = two_player_game()
        >>> uniform = [np.full((2, 2), 0.5)] * 2
        >>> v = evaluate_policy(g, product_team_table(g, uniform), joint_adversary(g, uniform))
        >>> br = certified_agent_best_response(g, uniform, uniform, 0, baseline=v[0])
        >>> br.complete, br.upper < 1e-9, br.boxes
        (True, True, 1)
    """
    if not (isinstance(tol, (int, float)) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    R, P = agent_linear_model(game, agent_policies, adversary_policies, i)
    n_s, na = game.num_states, game.action_sizes[i]
    gam = game.gamma
    W = np.eye(n_s) if weights is None else np.atleast_2d(np.asarray(weights, dtype=float))
    if W.shape[1] != n_s or np.any(W < 0):
        raise ValueError(f"weights must be non-negative with {n_s} columns")
    if baseline is None:
        v0 = evaluate_policy(game, product_team_table(game, agent_policies), joint_adversary(game, adversary_policies))[i]
        base = W @ v0
    else:
        base = np.broadcast_to(np.asarray(baseline, dtype=float), (W.shape[0],)).copy()
    dim = n_s * na
    Rf, Pf = R.reshape(n_s, dim), P.reshape(n_s, n_s, dim)
    pnorm = np.abs(Pf).sum(1)  # (S, dim): ||P_j(s', ·)||₁
    eye = np.eye(n_s)
    wnorm = W.sum(1)

    def evaluate(theta):
        th = theta.reshape(len(theta), dim)
        Pm = np.einsum("std,bd->bst", Pf, th)
        v = np.linalg.solve(eye - gam * Pm, (th @ Rf.T)[..., None])[..., 0]
        return (v @ W.T - base).max(1), v, Pm

    best, best_pol = -np.inf, np.full((n_s, na), 1.0 / na)
    if na**n_s <= 4096:  # every deterministic policy: the old lower bound, now the incumbent
        acts = np.stack(np.unravel_index(np.arange(na**n_s), (na,) * n_s), axis=1)
        verts = np.eye(na)[acts]
        F, _, _ = evaluate(verts)
        k = int(F.argmax())
        best, best_pol = float(F[k]), verts[k].copy()
    lo, hi = np.zeros((1, n_s, na)), np.ones((1, n_s, na))
    evaluated, pruned_max, complete = 0, -np.inf, True
    while len(lo):
        keep_lo, keep_hi, keep_up = [], [], []
        for a in range(0, len(lo), chunk):
            L, H = lo[a : a + chunk], hi[a : a + chunk]
            nb = len(L)
            c = _feasible_point(L, H)
            F, v, Pm = evaluate(c)
            evaluated += nb
            k = int(F.argmax())
            if F[k] > best:
                best, best_pol = float(F[k]), c[k].copy()
            M = np.linalg.inv(eye - gam * Pm)  # (nb, S, S)
            J = Rf[None] + gam * np.einsum("std,bt->bsd", Pf, v)
            G = (M @ J).reshape(nb, n_s, n_s, na)  # (nb, S, S_obs, A^i): ∂v/∂θ at c
            gk = np.einsum("ks,bsoa->bkoa", W, G)
            lin = _simplex_linmax(gk, L[:, None], H[:, None]) - (gk * c[:, None]).sum((-1, -2))
            dmax = np.maximum(H - c, c - L).reshape(nb, dim)
            half_pd = 0.5 * (dmax @ pnorm.T).max(1)
            Gd = G[:, :, None] - G[:, None, :]
            span = (_simplex_linmax(Gd, L[:, None, None], H[:, None, None]) - (Gd * c[:, None, None]).sum((-1, -2)))
            span = np.maximum(span.reshape(nb, -1).max(1), 0.0)
            second = gam / (1.0 - gam) * half_pd * span
            up = (v @ W.T - base + lin + wnorm[None] * second[:, None]).max(1)
            keep_lo.append(L)
            keep_hi.append(H)
            keep_up.append(up)
        L, H, up = np.concatenate(keep_lo), np.concatenate(keep_hi), np.concatenate(keep_up)
        alive = up > best + tol  # against the final incumbent of this round
        if (~alive).any():
            pruned_max = max(pruned_max, float(up[~alive].max()))
        L, H, up = L[alive], H[alive], up[alive]
        if not len(L):
            break
        if evaluated >= max_boxes:
            pruned_max, complete = max(pruned_max, float(up.max())), False
            break
        # split every surviving box in half along its widest coordinate
        w = (H - L).reshape(len(L), dim)
        o, a_ = np.unravel_index(w.argmax(1), (n_s, na))
        rows = np.arange(len(L))
        mid = 0.5 * (L[rows, o, a_] + H[rows, o, a_])
        lo1, hi1, lo2, hi2 = L.copy(), H.copy(), L.copy(), H.copy()
        hi1[rows, o, a_] = mid
        lo2[rows, o, a_] = mid
        lo, hi = _tighten(np.concatenate([lo1, lo2]), np.concatenate([hi1, hi2]))
        ok = (lo <= hi + 1e-15).all((-1, -2))
        lo, hi = lo[ok], np.maximum(hi[ok], lo[ok])
    return AgentBestResponse(
        lower=float(best), upper=float(max(best, pruned_max)), policy=best_pol, boxes=evaluated, complete=complete
    )


#: what :func:`exploitability` searches, per kind of player (also printed in the CLI's JSON)
SEARCHED = {
    "stochastic": {
        "agents": "every stochastic memoryless observation-based policy pi^i(a^i | observed state) "
        "(branch and bound over the product of simplices, certified: the reported gain is an upper bound "
        "within tol of a gain some policy attains)",
        "adversaries": "every policy rho^i(b^i | true state), stochastic included (exact MDP best response "
        "by policy iteration; a deterministic one is optimal)",
    },
    "deterministic": {
        "agents": "deterministic observation-based policies only (a LOWER bound: a stochastic deviation "
        "may gain more)",
        "adversaries": "every policy rho^i(b^i | true state) (exact MDP best response)",
    },
}


def exploitability(
    game: TabularMGSPA,
    agent_policies: list,
    adversary_policies: list,
    *,
    agent_deviations: str = "stochastic",
    tol: float | None = None,
) -> dict:
    """Best-response gains of every player in the real MG-SPA.

    Args:
        agent_deviations: ``"stochastic"`` (default): every memoryless observation-based policy,
            certified by :func:`certified_agent_best_response`; ``"deterministic"``: only the
            deterministic ones (a lower bound; faster).
        tol: certification tolerance of the agents' search (default ``1e-6`` times the value scale
            ``max|r| / (1 − γ)``).

    Returns a dict with ``"per_state"`` (player -> ``max_s [gain(s)]``, the RE inequality in every
    state; for agents under ``"stochastic"``: the certified UPPER bound), ``"per_state_lower"`` (the
    gain some found deviation attains), ``"initial"`` / ``"initial_lower"`` (the same for
    ``E_{s~initial} v(s)``), ``"deviations"`` (agent -> the best deviation found for ``per_state``),
    ``"searched"`` (what was searched, in words), ``"tol"`` and ``"value"`` ((N, S) values).
    """
    if agent_deviations not in SEARCHED:
        raise ValueError(f"agent_deviations must be one of {tuple(SEARCHED)}, got {agent_deviations!r}")
    T = product_team_table(game, agent_policies)
    rho = joint_adversary(game, adversary_policies)
    v = evaluate_policy(game, T, rho)
    if tol is None:
        tol = 1e-6 * max(1.0, float(np.abs(game.reward).max()) / (1.0 - game.gamma))
    per_state, initial, per_state_lo, initial_lo, deviations = {}, {}, {}, {}, {}
    mu = game.initial
    for i in range(game.num_agents):
        key = f"agent_{i}"
        if agent_deviations == "deterministic":
            vals, acts = agent_best_response(game, agent_policies, adversary_policies, i)
            gains = (vals - v[i][None]).max(1)
            per_state[key] = per_state_lo[key] = float(max(0.0, gains.max()))
            initial[key] = initial_lo[key] = float(max(0.0, (vals @ mu).max() - v[i] @ mu))
            deviations[key] = np.eye(game.action_sizes[i])[acts[int(gains.argmax())]]
            continue
        br = certified_agent_best_response(game, agent_policies, adversary_policies, i, baseline=v[i], tol=tol)
        bi = certified_agent_best_response(
            game, agent_policies, adversary_policies, i, weights=mu[None], baseline=v[i] @ mu, tol=tol
        )
        per_state[key], per_state_lo[key] = float(max(0.0, br.upper)), float(max(0.0, br.lower))
        initial[key], initial_lo[key] = float(max(0.0, bi.upper)), float(max(0.0, bi.lower))
        deviations[key] = br.policy
    for i in range(game.num_agents):
        vb, _ = adversary_best_response(game, agent_policies, adversary_policies, i)
        key = f"adversary_{i}"
        per_state[key] = per_state_lo[key] = float(max(0.0, (v[i] - vb).max()))
        initial[key] = initial_lo[key] = float(max(0.0, v[i] @ mu - vb @ mu))
    return {
        "per_state": per_state,
        "per_state_lower": per_state_lo,
        "initial": initial,
        "initial_lower": initial_lo,
        "deviations": deviations,
        "searched": SEARCHED[agent_deviations],
        "agent_deviations": agent_deviations,
        "tol": float(tol),
        "value": v,
    }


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
