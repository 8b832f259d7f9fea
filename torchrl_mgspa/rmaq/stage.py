"""The stage game of RMAQ: one game over ALL true states, agents acting on their perturbed observations.

Given ``q(s, a, b)`` (shared reward: ``q^1 = ... = q^N``), the stage game has

* state adversary ``ĩ``: sees the true state ``s`` and picks ``b^ĩ ~ ρ^ĩ(· | s)`` among the allowed
  perturbations (the ε-ball);
* agent ``i``: sees only ``s̃^i = f(s, b^ĩ)`` and picks ``a^i ~ π^i(· | s̃^i)``. One policy per
  *observation*, shared by every true state that can produce that observation — this is the whole
  point: a solver that lets ``π^i`` differ between true states undoes the perturbation (100 instead of
  50 on the two-player game, formulation ``"per_state"``, kept only to show that);
* payoff in state ``s``: ``G_s = E[q(s, a, b)]``.

Since one team strategy serves all states, the states' payoffs must be combined. Formulations:

``"regret"`` (default)
    The team minimises its worst shortfall ``max_s [u*_s − min_ρ G_s]`` from ``u*_s``, the value of
    the paper's per-state extensive-form game at ``s`` (appendix "Extensive-form game", where the
    team may use a different strategy in every state). When one team strategy attains every
    ``u*_s`` (e.g. no perturbation power, ``ε = 0``) this is exactly the paper's per-state EFG
    equilibrium in every state; otherwise it is the robust compromise that does not trade one state's
    value for another's beyond the unavoidable.
``"worst_state"``
    ``max min_s min_ρ G_s`` (nature also picks the true state).
``"weighted"``
    ``max Σ_s μ_s min_ρ G_s`` with a fixed prior ``μ`` over true states (a chance node). It trades
    states: on the two-player game it picks constant policies (evidence in docs/rmaq.md).
``"per_state"``
    The paper's per-state EFG on its own in every state: the team strategy depends on the true state.
    NOT an MG-SPA policy; returns the perturbation-undoing value.

Reduction to a linear program. The team is allowed ex-ante correlation (a shared random seed, no
communication): a team strategy is a distribution ``x`` over joint deterministic observation-based
policies ``k = (σ^1, ..., σ^N)``, ``σ^i: S → A^i``. The adversaries likewise correlate. The stage
game is then a two-player zero-sum game, team (columns) against "nature" (rows ``(s, b)``: a true
state and a joint perturbation), with payoff ``H[(s, b), k] = q(s, k(f(s, b)), b) − c_s``
(``c_s = u*_s`` for ``"regret"``, 0 for ``"worst_state"``), solved exactly by HiGHS and certified by
its duality gap. The MG-SPA's policies are products ``Π_i π^i``: the solution reports the
marginals, whether the correlated strategies ARE products (realisation-equivalent), and the
exploitability of the product policies in the stage game, so a non-product answer is never passed
off as an equilibrium. Only shared rewards are supported (the paper's Assumption 1-(5)); anything
else raises ``ValueError``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog

from torchrl_mgspa.envs.tabular import TabularMGSPA
from torchrl_mgspa.rmaq.matrix_game import MatrixGameSolver

__all__ = ["FORMULATIONS", "StageSolution", "StageGameSolver", "solve_stage_game", "product_team_table"]

FORMULATIONS = ("regret", "worst_state", "weighted", "per_state")
_MAX_TEAM_POLICIES = 1 << 16


@dataclass
class StageSolution:
    """An exact solution of the stage game (see the module docstring).

    Attributes:
        formulation: which combination of states was solved.
        team_mixture: ``(K,)`` distribution over joint deterministic team policies (``(S, K)`` for
            ``"per_state"``).
        team_table: ``(S, O, |A|)``: ``P(a | true state, joint observation)`` of the correlated team
            strategy; identical across true states unless ``"per_state"``.
        agent_policies: per agent ``(S_obs, |A^i|)`` marginals ``π^i(a^i | s̃^i)`` (``(S, S_obs, |A^i|)``
            for ``"per_state"``).
        adversary_joint: ``(S, |B|)`` joint ``ρ(b | s)``.
        adversary_policies: per adversary ``(S, |B^ĩ|)`` marginals ``ρ^ĩ(b^ĩ | s)``.
        state_values: ``(S,)``: ``E[q(s, a, b)]`` under the (correlated) solution.
        reference: ``(S,)``: ``u*_s``, the per-state EFG value (``"regret"`` / ``"per_state"``).
        gap: duality gap of the zero-sum team-vs-nature game (0 at an exact equilibrium).
        team_product, adversary_product: whether the correlated strategies equal the product of
            their marginals.
        product_loss: with ``solve(..., product=True)``: how much guaranteed stage value the reported
            product team strategy gives up against the correlated optimum (0: it is optimal too, and
            ``gap`` certifies it); > 0: no product strategy of the searched form is optimal.
        exploitability: (property, computed on first use) per player, gain of a unilateral deviation of
            the PRODUCT policies in the stage game: agents in the formulation's objective weighted by
            nature's state marginal, adversaries per state (max over states).
        per_state_gain: (property) per agent, ``max_s max_σ [G_s(σ, π^{-i}) − G_s(π)]``: the strongest (per-state,
            the paper's RE inequality) deviation gain; 0 is not achievable in general with policies
            shared across states.
    """

    formulation: str
    team_mixture: np.ndarray
    team_table: np.ndarray
    agent_policies: list
    adversary_joint: np.ndarray
    adversary_policies: list
    state_values: np.ndarray
    reference: np.ndarray | None
    gap: float
    team_product: bool
    adversary_product: bool
    product_loss: float = 0.0
    q: np.ndarray | None = field(default=None, repr=False)
    state_weights: np.ndarray | None = field(default=None, repr=False)
    game: TabularMGSPA | None = field(default=None, repr=False)
    _gains: tuple | None = field(default=None, repr=False)

    def _diagnose(self) -> tuple:
        if self._gains is None:
            if self.formulation == "per_state":
                self._gains = ({}, {})
            else:
                self._gains = stage_exploitability(
                    self.game, self.q, self.agent_policies, self.adversary_policies, state_weights=self.state_weights
                )
        return self._gains

    @property
    def exploitability(self) -> dict:
        """Per player: gain of a unilateral deviation from the PRODUCT policies (computed on first use)."""
        return self._diagnose()[0]

    @property
    def per_state_gain(self) -> dict:
        return self._diagnose()[1]

    @property
    def max_exploitability(self) -> float:
        return max(self.exploitability.values()) if self.exploitability else 0.0


class StageGameSolver:
    """Solves the stage game of a fixed finite MG-SPA for many ``q`` tables (precomputes the indexing).

    Args:
        game: the MG-SPA (shared rewards required).
        formulation: one of :data:`FORMULATIONS`.
        state_weights: prior ``μ`` over true states for ``"weighted"`` (default: ``game.initial``).
        tol: accepted duality gap (relative).
        product_tol: tolerance for "the correlated strategy is a product".

    Examples:
        >>> from torchrl_mgspa.envs.tabular import two_player_game
        >>> game = two_player_game()
        >>> q = np.broadcast_to(game.reward[0], game.reward.shape[1:]).copy()  # one-step game
        >>> sol = StageGameSolver(game).solve(q)
        >>> np.round(sol.state_values, 6).tolist(), sol.gap < 1e-9
        ([0.5, 0.5], True)
    """

    def __init__(
        self,
        game: TabularMGSPA,
        *,
        formulation: str = "regret",
        state_weights: np.ndarray | None = None,
        tol: float = 1e-9,
        product_tol: float = 1e-7,
    ) -> None:
        if not isinstance(game, TabularMGSPA):
            raise ValueError(f"game must be a TabularMGSPA, got {type(game).__name__}")
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {formulation!r}")
        if not game.shared_reward:
            raise ValueError(
                "the exact stage-game solver needs a shared reward (the paper's Assumption 1-(5)); for other "
                "reward structures the 2N-player stage game is general-sum and no sound solver is provided"
            )
        self.game = game
        self.formulation = formulation
        self.product_tol = product_tol
        n, n_s = game.num_agents, game.num_states
        if state_weights is None:
            state_weights = game.initial
        mu = np.asarray(state_weights, dtype=float)
        if mu.shape != (n_s,) or np.any(mu < 0) or abs(mu.sum() - 1) > 1e-8:
            raise ValueError(f"state_weights must be a probability vector of length {n_s}")
        self.mu = mu
        # per-agent deterministic observation-based policies: D[i][k_i, o] = action
        self.pure = []
        for na in game.action_sizes:
            ki = na**n_s
            if ki > _MAX_TEAM_POLICIES:
                raise ValueError(f"{na}^{n_s} deterministic policies per agent: too large for the exact stage solver")
            self.pure.append(np.stack(np.unravel_index(np.arange(ki), (na,) * n_s), axis=1))
        self.k_sizes = tuple(d.shape[0] for d in self.pure)
        K = int(np.prod(self.k_sizes))
        if K > _MAX_TEAM_POLICIES:
            raise ValueError(
                f"the team has {K} joint deterministic observation-based policies (> {_MAX_TEAM_POLICIES}): "
                "too large for the exact stage-game LP"
            )
        self.K = K
        kidx = np.stack(np.unravel_index(np.arange(K), self.k_sizes), axis=1)  # (K, N)
        obs = game.observations()  # (S, B, N)
        acts = np.stack([self.pure[i][kidx[None, None, :, i], obs[:, :, None, i]] for i in range(n)], axis=-1)
        self.J = np.ravel_multi_index(tuple(np.moveaxis(acts, -1, 0)), game.action_sizes)  # (S, B, K)
        self.kidx = kidx
        self.allowed = game.joint_allowed()  # (S, B)
        self.rows = np.argwhere(self.allowed)  # (R, 2): (s, b)
        self.obs_joint = np.ravel_multi_index(tuple(np.moveaxis(obs, -1, 0)), (n_s,) * n)  # (S, B)
        self.O = n_s**n
        self.obs_of_joint = np.stack(np.unravel_index(np.arange(self.O), (n_s,) * n), axis=1)  # (O, N)
        self._s_idx = np.arange(n_s)[:, None, None]
        self._b_idx = np.arange(game.num_joint_perturbations)[None, :, None]
        self._joint_solver = MatrixGameSolver(tol=tol)
        self._state_solvers = [MatrixGameSolver(tol=tol) for _ in range(n_s)]
        self._state_cache: dict[int, tuple] = {}
        # joint action of every joint pure policy at every joint observation, and per-agent one-hots
        self.JA = np.ravel_multi_index(
            tuple(self.pure[i][kidx[:, i][:, None], self.obs_of_joint[None, :, i]] for i in range(n)), game.action_sizes
        )  # (K, O)
        self._act_onehot = [np.eye(na)[self.pure[i][kidx[:, i]]] for i, na in enumerate(game.action_sizes)]  # (K, S, na)
        self.lp_calls_weighted = 0

    # ---- payoffs -----------------------------------------------------------------------------
    def payoff(self, q: np.ndarray) -> np.ndarray:
        """``M[s, b, k] = q(s, k(f(s, b)), b)`` for every true state, joint perturbation and team policy."""
        return q[self._s_idx, self.J, self._b_idx]

    def _state_game(self, M: np.ndarray, s: int, cache_key=None):
        rows_b = np.flatnonzero(self.allowed[s])
        if cache_key is not None:
            hit = self._state_cache.get(s)
            if hit is not None and hit[0] == cache_key:
                return hit[1]
        sol = self._state_solvers[s].solve(M[s, rows_b, :])
        out = (rows_b, sol)
        if cache_key is not None:
            self._state_cache[s] = (cache_key, out)
        return out

    @property
    def lp_calls(self) -> int:
        return self._joint_solver.lp_calls + sum(s.lp_calls for s in self._state_solvers) + self.lp_calls_weighted

    # ---- solve -------------------------------------------------------------------------------
    def solve(self, q: np.ndarray, *, changed_states=None, product: bool = False) -> StageSolution:
        """Solve the stage game on ``q`` of shape ``(S, |A|, |B|)`` or ``(N, S, |A|, |B|)`` (shared).

        Args:
            q: action values.
            changed_states: states whose ``q`` changed since the last call (the per-state reference
                games of the others are reused); ``None`` re-solves all.
            product: if the optimal correlated team strategy is not a product, look for an optimal
                one that is (all agents but one deterministic, see :meth:`_product_refinement`).
        """
        game = self.game
        q = np.asarray(q, dtype=float)
        if q.ndim == 4:
            if not np.allclose(q, q[:1]):
                raise ValueError("q differs between agents: the exact stage solver needs shared rewards")
            q = q[0]
        expected = (game.num_states, game.num_joint_actions, game.num_joint_perturbations)
        if q.shape != expected:
            raise ValueError(f"q must have shape {expected} (or (N, ...)), got {q.shape}")
        M = self.payoff(q)
        n_s = game.num_states
        if changed_states is None:
            self._state_cache.clear()
        else:
            for s in changed_states:
                self._state_cache.pop(int(s), None)
        ref = None
        if self.formulation in ("regret", "per_state"):
            ref = np.empty(n_s)
            state_sols = []
            for s in range(n_s):
                rows_b, sol = self._state_game(M, s, cache_key=0)
                ref[s] = sol.value
                state_sols.append((rows_b, sol))
        if self.formulation == "per_state":
            return self._finish_per_state(q, M, ref, state_sols)
        if self.formulation == "weighted":
            x, y_sb, gap = self._solve_weighted(M)
        else:
            c = ref[self.rows[:, 0]] if self.formulation == "regret" else 0.0
            H = M[self.rows[:, 0], self.rows[:, 1], :] - (c if np.ndim(c) == 0 else c[:, None])
            sol = self._joint_solver.solve(H)
            x, gap = sol.x, sol.gap
            y_sb = np.zeros(self.allowed.shape)
            y_sb[self.rows[:, 0], self.rows[:, 1]] = sol.y
            if product:
                out = self._finish(q, M, x, y_sb, gap, ref)
                if out.team_product:
                    return out
                x_prod, gap_prod, loss = self._product_refinement(H, sol, out)
                out = self._finish(q, M, x_prod, y_sb, gap_prod, ref)
                out.product_loss = loss
                return out
        return self._finish(q, M, x, y_sb, gap, ref)

    def _product_refinement(self, H: np.ndarray, sol, correlated: StageSolution, max_profiles: int = 4096):
        """The best product team strategy among: the marginals' product, and every strategy in which all
        agents but one are deterministic (the remaining agent's best mix, one LP per profile).

        If one attains the correlated optimum it is, with nature's optimal ``y`` (which already caps
        every correlated team deviation at the value), again an exact equilibrium, certified by the
        duality gap of ``(x', y)``. Otherwise the best one is returned with ``product_loss > 0``: the
        value the product restriction costs, and the solution's exploitability says the rest.
        Returns ``(x', gap of (x', y), loss)``.
        """
        n = self.game.num_agents
        tol = self._joint_solver.tol * max(1.0, float(np.abs(H).max()))
        # candidate 0: the product of the marginals, as a distribution over joint pure policies
        marg = []
        for i in range(n):
            pi = correlated.agent_policies[i]  # (S, na)
            acts = self.pure[i]  # (K_i, S)
            marg.append(np.prod(pi[np.arange(pi.shape[0])[None, :], acts], axis=1))  # (K_i,)
        x_best = np.ones(self.K)
        for i in range(n):
            x_best = x_best * marg[i][self.kidx[:, i]]
        best_val = float((H @ x_best).min())
        for i in range(n):
            others = [j for j in range(n) if j != i]
            n_prof = int(np.prod([self.k_sizes[j] for j in others])) if others else 1
            if n_prof > max_profiles:
                continue
            for prof in range(n_prof):
                fixed = np.unravel_index(prof, [self.k_sizes[j] for j in others]) if others else ()
                mask = np.ones(self.K, dtype=bool)
                for j, kj in zip(others, fixed):
                    mask &= self.kidx[:, j] == kj
                cols = np.flatnonzero(mask)
                sub = MatrixGameSolver(tol=self._joint_solver.tol).solve(H[:, cols])
                if sub.value > best_val:
                    best_val = sub.value
                    x_best = np.zeros(self.K)
                    x_best[cols] = sub.x
                if best_val >= sol.value - tol:
                    break
            if best_val >= sol.value - tol:
                break
        gap = float((sol.y @ H).max()) - float((H @ x_best).min())
        return x_best, gap, max(0.0, float(sol.value - best_val))

    def _solve_weighted(self, M: np.ndarray):
        # max sum_s mu_s t_s  s.t.  t_s <= M[s, b] x for allowed b, sum x = 1 (not a single matrix game)
        n_s, K, R = self.game.num_states, self.K, len(self.rows)
        c = np.zeros(K + n_s)
        c[K:] = -self.mu
        A = np.zeros((R, K + n_s))
        A[:, :K] = -M[self.rows[:, 0], self.rows[:, 1], :]
        A[np.arange(R), K + self.rows[:, 0]] = 1.0
        A_eq = np.zeros((1, K + n_s))
        A_eq[0, :K] = 1.0
        res = linprog(
            c, A_ub=A, b_ub=np.zeros(R), A_eq=A_eq, b_eq=[1.0], bounds=[(0, None)] * K + [(None, None)] * n_s, method="highs"
        )
        self.lp_calls_weighted += 1
        if res.status != 0:
            raise RuntimeError(f"HiGHS failed on the weighted stage game: {res.message}")
        x = np.clip(res.x[:K], 0, None)
        x /= x.sum()
        y = np.clip(-res.ineqlin.marginals, 0, None)
        y_sb = np.zeros(self.allowed.shape)
        y_sb[self.rows[:, 0], self.rows[:, 1]] = y
        # gap: team best response to the adversaries' per-state mixtures vs the guaranteed value
        G = M[self.rows[:, 0], self.rows[:, 1], :]
        guaranteed = float(sum(self.mu[s] * (G[self.rows[:, 0] == s] @ x).min() for s in range(n_s) if self.mu[s] > 0))
        best = float((y @ G).max())
        return x, y_sb, max(0.0, best - guaranteed)

    # ---- assembling the answer ---------------------------------------------------------------
    def _marginals(self, x: np.ndarray) -> list:
        return [np.einsum("k,koa->oa", x, oh) for oh in self._act_onehot]

    def _correlated_table(self, x: np.ndarray) -> np.ndarray:
        """``(O, |A|)``: ``P(a | joint observation)`` of a distribution over joint pure team policies."""
        support = np.flatnonzero(x > 0)
        T = np.zeros((self.O, self.game.num_joint_actions))
        np.add.at(T, (np.broadcast_to(np.arange(self.O), (len(support), self.O)), self.JA[support]), x[support, None])
        return T

    def _adversary(self, M: np.ndarray, x: np.ndarray, y_sb: np.ndarray):
        """Joint ``ρ(b|s)``: nature's conditional where it puts mass, a best response elsewhere."""
        game = self.game
        rho = np.zeros(self.allowed.shape)
        w = y_sb.sum(1)
        values = M @ x  # (S, B)
        for s in range(game.num_states):
            if w[s] > 1e-12:
                rho[s] = y_sb[s] / w[s]
            else:
                v = np.where(self.allowed[s], values[s], np.inf)
                best = v <= v.min() + 1e-12 * max(1.0, abs(v.min()))
                rho[s] = best / best.sum()
        return rho, w

    def _adv_marginals(self, rho: np.ndarray) -> list:
        jb = self.game.joint_perturbation_index
        out = []
        for i, nb in enumerate(self.game.perturbation_sizes):
            m = np.zeros((self.game.num_states, nb))
            for b in range(nb):
                m[:, b] = rho[:, jb[:, i] == b].sum(1)
            out.append(m)
        return out

    def _finish(self, q, M, x, y_sb, gap, ref) -> StageSolution:
        game = self.game
        n_s = game.num_states
        rho, w = self._adversary(M, x, y_sb)
        pis = self._marginals(x)
        T_corr = self._correlated_table(x)
        T_prod = product_team_table(game, pis)
        team_product = bool(np.abs(T_corr - T_prod).max() <= self.product_tol)
        rho_list = self._adv_marginals(rho)
        rho_prod = joint_adversary(game, rho_list)
        adv_product = bool(np.abs(rho_prod - rho).max() <= self.product_tol)
        values = (rho * (M @ x)).sum(1)
        weights = w if self.formulation != "weighted" else self.mu
        if weights.sum() <= 0:
            weights = np.full(n_s, 1.0 / n_s)
        return StageSolution(
            formulation=self.formulation,
            team_mixture=x,
            team_table=np.broadcast_to(T_corr, (n_s, *T_corr.shape)).copy(),
            agent_policies=pis,
            adversary_joint=rho,
            adversary_policies=rho_list,
            state_values=values,
            reference=ref,
            gap=float(gap),
            team_product=team_product,
            adversary_product=adv_product,
            q=q,
            state_weights=weights / weights.sum(),
            game=game,
        )

    def _finish_per_state(self, q, M, ref, state_sols) -> StageSolution:
        game = self.game
        n_s = game.num_states
        X = np.zeros((n_s, self.K))
        rho = np.zeros(self.allowed.shape)
        gap = 0.0
        for s, (rows_b, sol) in enumerate(state_sols):
            X[s] = sol.x
            rho[s, rows_b] = sol.y
            gap = max(gap, sol.gap)
        T = np.stack([self._correlated_table(X[s]) for s in range(n_s)])
        pis = [np.stack([self._marginals(X[s])[i] for s in range(n_s)]) for i in range(game.num_agents)]
        values = np.array([(rho[s] * (M[s] @ X[s])).sum() for s in range(n_s)])
        return StageSolution(
            formulation="per_state",
            team_mixture=X,
            team_table=T,
            agent_policies=pis,
            adversary_joint=rho,
            adversary_policies=self._adv_marginals(rho),
            state_values=values,
            reference=ref,
            gap=float(gap),
            team_product=False,
            adversary_product=False,
            q=q,
            game=game,
        )


def solve_stage_game(game: TabularMGSPA, q: np.ndarray, *, formulation: str = "regret", **kwargs) -> StageSolution:
    """One-off :meth:`StageGameSolver.solve` (builds the indexing each call; use the class in loops)."""
    return StageGameSolver(game, formulation=formulation, **kwargs).solve(q)


# ---- product policies ------------------------------------------------------------------------
def product_team_table(game: TabularMGSPA, agent_policies: list) -> np.ndarray:
    """``(O, |A|)``: ``P(a | joint observation) = Π_i π^i(a^i | s̃^i)`` for observation-based policies."""
    n, n_s = game.num_agents, game.num_states
    obs = np.stack(np.unravel_index(np.arange(n_s**n), (n_s,) * n), axis=1)
    ja = game.joint_action_index
    T = np.ones((n_s**n, game.num_joint_actions))
    for i, pi in enumerate(agent_policies):
        pi = np.asarray(pi, dtype=float)
        if pi.shape != (n_s, game.action_sizes[i]):
            raise ValueError(f"agent_policies[{i}] must have shape {(n_s, game.action_sizes[i])}, got {pi.shape}")
        T = T * pi[obs[:, i][:, None], ja[:, i][None, :]]
    return T


def joint_adversary(game: TabularMGSPA, adversary_policies: list) -> np.ndarray:
    """``(S, |B|)``: ``ρ(b | s) = Π_ĩ ρ^ĩ(b^ĩ | s)``."""
    jb = game.joint_perturbation_index
    rho = np.ones((game.num_states, game.num_joint_perturbations))
    for i, r in enumerate(adversary_policies):
        r = np.asarray(r, dtype=float)
        if r.shape != (game.num_states, game.perturbation_sizes[i]):
            raise ValueError(f"adversary_policies[{i}] must have shape {(game.num_states, game.perturbation_sizes[i])}")
        rho = rho * r[:, jb[:, i]]
    return rho


def _stage_values(game, q, T, rho):
    """``G[..., s, b] = Σ_a T[..., o(s,b), a] q(s, a, b)`` for team tables with leading batch dims."""
    obs_joint = _obs_joint(game)
    Tsb = T[..., obs_joint, :]  # (..., S, B, A)
    return np.einsum("...sba,sab->...sb", Tsb, q)


def _obs_joint(game):
    obs = game.observations()
    return np.ravel_multi_index(tuple(np.moveaxis(obs, -1, 0)), (game.num_states,) * game.num_agents)


def stage_exploitability(game: TabularMGSPA, q: np.ndarray, agent_policies: list, adversary_policies: list, *, state_weights):
    """Unilateral deviation gains of product policies in the stage game on ``q`` (``(S, |A|, |B|)``).

    Returns ``(gains, per_state_gains)``: ``gains["agent_i"]`` is agent i's best gain, over its
    deterministic observation-based policies, in ``Σ_s w_s G_s``; ``gains["adversary_i"]`` is
    ``max_s [G_s − min_{b^ĩ} G_s]``; ``per_state_gains["agent_i"]`` is ``max_s max_σ [G_s(σ) − G_s]``.
    Deterministic deviations suffice: every G_s is linear in one player's policy.
    """
    n, n_s = game.num_agents, game.num_states
    w = np.asarray(state_weights, dtype=float)
    rho = joint_adversary(game, adversary_policies)
    T = product_team_table(game, agent_policies)
    G_sb = _stage_values(game, q, T, rho)  # (S, B)
    G = (rho * G_sb).sum(1)
    gains, per_state = {}, {}
    obs = np.stack(np.unravel_index(np.arange(n_s**n), (n_s,) * n), axis=1)
    ja = game.joint_action_index
    for i in range(n):
        others = np.ones_like(T)
        for j, pi in enumerate(agent_policies):
            if j != i:
                others = others * np.asarray(pi)[obs[:, j][:, None], ja[:, j][None, :]]
        D = np.stack(np.unravel_index(np.arange(game.action_sizes[i] ** n_s), (game.action_sizes[i],) * n_s), axis=1)
        own = (D[:, obs[:, i]][:, :, None] == ja[None, None, :, i]).astype(float)  # (Ki, O, A)
        Gd = (rho[None] * _stage_values(game, q, own * others[None], rho)).sum(-1)  # (Ki, S)
        gains[f"agent_{i}"] = float(max(0.0, (Gd @ w).max() - G @ w))
        per_state[f"agent_{i}"] = float(max(0.0, (Gd - G[None]).max()))
    jb = game.joint_perturbation_index
    for i, nb in enumerate(game.perturbation_sizes):
        others = np.ones_like(rho)
        for j, r in enumerate(adversary_policies):
            if j != i:
                others = others * np.asarray(r)[:, jb[:, j]]
        best = np.full(n_s, np.inf)
        for b in range(nb):
            ok = game.allowed[i][:, b]
            vb = (others * (jb[:, i] == b)[None] * G_sb).sum(1)
            best = np.where(ok, np.minimum(best, vb), best)
        gains[f"adversary_{i}"] = float(max(0.0, (G - best).max()))
    return gains, per_state
