"""Robust multi-agent Q-learning (RMAQ, the paper's update ``def_qlearning``) and robust value iteration.

RMAQ update, for every agent ``i``, at the visited ``(s_t, a_t, b_t)``::

    q^i(s_t, a_t, b_t) <- (1 − α) q^i(s_t, a_t, b_t)
                          + α [r^i_t + γ Σ_{a', b'} π*(a' | s̃_{t+1}) ρ*(b' | s_{t+1}) q^i(s_{t+1}, a', b')]

where ``(π*, ρ*)`` solves the stage game built on ``q`` (:mod:`torchrl_mgspa.rmaq.stage`; the
stage game is re-solved after every update, exactly and certified). Behaviour: with probability
``explore`` every agent and adversary acts uniformly at random over its allowed actions (so every
``(s, a, b)`` keeps being visited, the paper's Assumption "visited infinitely often"); otherwise the
adversaries sample ``b ~ ρ*(· | s)`` and the agents ``a^i ~ π*^i(· | f(s, b^ĩ))``. Episodes of
``episode_length`` steps start from ``game.initial``; the last step of an episode still bootstraps
(time limit, not termination).

Two different numbers come out and must not be confused:

* ``q_value``: ``E_{π*, ρ*}[q(s, a, b)]``, the value the learned Q-table claims;
* ``policy_value``: the EXACT value of the learned joint policy in the MG-SPA (a linear solve).

With ``lr = 0.1`` and ``γ = 0.99`` the first converges slowly (each update moves an entry 10% towards
a target that itself lags), while the learned policy can be right long before.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from torchrl_mgspa.envs.tabular import TabularMGSPA
from torchrl_mgspa.rmaq.evaluation import evaluate_policy, exploitability
from torchrl_mgspa.rmaq.stage import StageGameSolver, StageSolution, joint_adversary, product_team_table

__all__ = ["RMAQ", "RMAQResult", "robust_value_iteration"]


@dataclass
class RMAQResult:
    """What a run of :class:`RMAQ` produced (see :meth:`to_dict` for the JSON form)."""

    q: np.ndarray
    stage: StageSolution
    q_value: np.ndarray
    policy_value: np.ndarray
    exploitability: dict
    steps: int
    wall_seconds: float
    cpu_seconds: float  # CPU time of this process (wall time is inflated on a shared machine)
    steps_to_within: int | None
    within_tol: float
    reference_value: np.ndarray | None
    max_stage_gap: float  # over the stage solves the updates used (the certified correlated equilibria)
    lp_calls: int
    stage_solves: int
    history: dict = field(default_factory=dict)

    def to_dict(self, game: TabularMGSPA) -> dict:
        names = list(game.state_names) if game.state_names else [str(s) for s in range(game.num_states)]
        n = game.num_agents

        def per_state(arr):
            return {names[s]: float(arr[s]) for s in range(len(names))}

        policies = {}
        for i, pi in enumerate(self.stage.agent_policies):
            if pi.ndim == 3:  # "per_state": a table per TRUE state (not an MG-SPA policy)
                policies[f"agent_{i}"] = {
                    f"true_{names[s]}_observed_{names[o]}": [float(p) for p in pi[s, o]]
                    for s in range(len(names)) for o in range(len(names))
                }
            else:
                policies[f"agent_{i}"] = {f"observed_{names[o]}": [float(p) for p in pi[o]] for o in range(len(names))}
        for i, rho in enumerate(self.stage.adversary_policies):
            policies[f"adversary_{i}"] = {f"true_{names[s]}": [float(p) for p in rho[s]] for s in range(len(names))}
        return {
            "policy_value": {f"agent_{i}": per_state(self.policy_value[i]) for i in range(n)},
            "q_value": {f"agent_{i}": per_state(self.q_value[i]) for i in range(n)},
            "exploitability": self.exploitability["per_state"],
            "exploitability_initial": self.exploitability["initial"],
            "policies": policies,
            "team_policy_is_product": bool(self.stage.team_product),
            "adversary_policy_is_product": bool(self.stage.adversary_product),
            "product_loss": float(self.stage.product_loss),
            "stage_exploitability": self.stage.exploitability,
            "max_stage_gap": self.max_stage_gap,
            "reference_value": None if self.reference_value is None else {
                f"agent_{i}": per_state(self.reference_value[i]) for i in range(n)
            },
            "steps_to_within": self.steps_to_within,
            "within_tol": self.within_tol,
            "formulation": self.stage.formulation,
            "steps": self.steps,
            "stage_solves": self.stage_solves,
            "lp_calls": self.lp_calls,
            "wall_seconds": self.wall_seconds,
            "cpu_seconds": self.cpu_seconds,
        }


def _check_positive_int(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


class RMAQ:
    """Tabular RMAQ on a finite MG-SPA.

    Args:
        game: the MG-SPA (shared rewards: the paper's Assumption; others raise ``ValueError``).
        lr: learning rate ``α`` in ``(0, 1]`` (paper: 0.1, constant).
        episode_length: steps per episode (paper: 25).
        explore: probability of a uniformly random joint ``(a, b)`` at a step, in ``[0, 1]``.
        formulation: stage-game formulation (see :mod:`torchrl_mgspa.rmaq.stage`; default ``"regret"``).
        seed: seed of the run's generator.
        reference_value: ``(N, S)`` target values (e.g. ṽ* from :func:`robust_value_iteration`): the
            run records the first step after which ``q_value`` stays... is within ``within_tol``
            (relative) of it in every state, for every agent.
        within_tol: relative tolerance for ``steps_to_within`` (default 1%).
        log_fn: called with one ``dict`` per episode (``episode``, ``step``, ``episode_reward`` per
            agent, ``q_value`` per agent and state, ``max_stage_gap``, ``lp_calls``, ``wall_seconds``).

    Examples:
        >>> from torchrl_mgspa.envs.tabular import two_player_game
        >>> res = RMAQ(two_player_game(), seed=0).run(250)
        >>> res.steps, res.max_stage_gap < 1e-6
        (250, True)
    """

    def __init__(
        self,
        game: TabularMGSPA,
        *,
        lr: float = 0.1,
        episode_length: int = 25,
        explore: float = 1.0,
        formulation: str = "regret",
        seed: int | None = 0,
        reference_value: np.ndarray | None = None,
        within_tol: float = 0.01,
        log_fn: Callable[[dict], None] | None = None,
    ) -> None:
        if not isinstance(game, TabularMGSPA):
            raise ValueError(f"game must be a TabularMGSPA, got {type(game).__name__}")
        if not (0.0 < float(lr) <= 1.0):
            raise ValueError(f"lr must be in (0, 1], got {lr!r}")
        if not (0.0 <= float(explore) <= 1.0):
            raise ValueError(f"explore must be in [0, 1], got {explore!r}")
        if not (0.0 < float(within_tol) < 1.0):
            raise ValueError(f"within_tol must be in (0, 1), got {within_tol!r}")
        self.game = game
        self.lr = float(lr)
        self.episode_length = _check_positive_int("episode_length", episode_length)
        self.explore = float(explore)
        self.solver = StageGameSolver(game, formulation=formulation)
        self.rng = np.random.default_rng(seed)
        self.reference_value = None if reference_value is None else np.asarray(reference_value, dtype=float)
        if self.reference_value is not None and self.reference_value.shape != (game.num_agents, game.num_states):
            raise ValueError(f"reference_value must have shape {(game.num_agents, game.num_states)}")
        self.within_tol = float(within_tol)
        self.log_fn = log_fn
        self.q = np.zeros((game.num_agents, game.num_states, game.num_joint_actions, game.num_joint_perturbations))
        #: visit counts of (s, a, b); disallowed b stay at 0
        self.visits = np.zeros(self.q.shape[1:], dtype=np.int64)
        self._allowed_b = [np.flatnonzero(m[s]) for m in game.allowed for s in range(game.num_states)]

    def _stage_value(self, sol: StageSolution, s: int) -> np.ndarray:
        """``Σ_{a,b} π*(a | s̃) ρ*(b | s) q^i(s, a, b)`` for every agent, with the solved (correlated) policy."""
        Tsb = sol.team_table[s][self.solver.obs_joint[s]]  # (B, A)
        w = sol.adversary_joint[s][:, None] * Tsb
        return np.einsum("ba,iab->i", w, self.q[:, s])

    def _act(self, sol: StageSolution, s: int) -> tuple[int, int]:
        game, rng = self.game, self.rng
        n, n_s = game.num_agents, game.num_states
        if rng.random() < self.explore:
            b = [int(rng.choice(self._allowed_b[i * n_s + s])) for i in range(n)]
            a = [int(rng.integers(na)) for na in game.action_sizes]
        else:
            rho = sol.adversary_joint[s]
            jb = int(rng.choice(len(rho), p=rho / rho.sum()))
            probs = sol.team_table[s][self.solver.obs_joint[s, jb]]
            ja = int(rng.choice(len(probs), p=probs / probs.sum()))
            return ja, jb
        return int(np.ravel_multi_index(a, game.action_sizes)), int(np.ravel_multi_index(b, game.perturbation_sizes))

    def run(self, steps: int = 7500) -> RMAQResult:
        """Run ``steps`` environment steps (one RMAQ update and one stage solve each)."""
        steps = _check_positive_int("steps", steps)
        game, rng = self.game, self.rng
        t0 = time.perf_counter()
        c0 = time.process_time()
        sol = self.solver.solve(self.q)
        solves, max_gap = 1, sol.gap
        s = int(rng.choice(game.num_states, p=game.initial))
        ep_reward = np.zeros(game.num_agents)
        steps_to_within, inside_since = None, None
        hist_q = []
        episode = 0
        for t in range(1, steps + 1):
            ja, jb = self._act(sol, s)
            r = game.reward[:, s, ja, jb]
            s_next = int(rng.choice(game.num_states, p=game.transition[s, ja, jb]))
            target = r + game.gamma * self._stage_value(sol, s_next)
            self.q[:, s, ja, jb] += self.lr * (target - self.q[:, s, ja, jb])
            self.visits[s, ja, jb] += 1
            sol = self.solver.solve(self.q, changed_states=[s])
            solves += 1
            max_gap = max(max_gap, sol.gap)
            ep_reward += r
            if self.reference_value is not None:
                qv = np.stack([self._stage_value(sol, x) for x in range(game.num_states)], axis=1)
                ok = np.all(np.abs(qv - self.reference_value) <= self.within_tol * np.abs(self.reference_value))
                if ok and inside_since is None:
                    inside_since = t
                elif not ok:
                    inside_since = None
            s = s_next
            if t % self.episode_length == 0:
                episode += 1
                qv = np.stack([self._stage_value(sol, x) for x in range(game.num_states)], axis=1)
                hist_q.append(qv)
                if self.log_fn is not None:
                    self.log_fn(
                        {
                            "episode": episode,
                            "step": t,
                            "episode_reward": ep_reward.tolist(),
                            "q_value": qv.tolist(),
                            "stage_gap": float(sol.gap),
                            "max_stage_gap": float(max_gap),
                            "lp_calls": int(self.solver.lp_calls),
                            "wall_seconds": time.perf_counter() - t0,
                        }
                    )
                ep_reward = np.zeros(game.num_agents)
                s = int(rng.choice(game.num_states, p=game.initial))
        steps_to_within = inside_since
        # the reported policy: the same stage game, refined to a product team strategy when an optimal
        # one exists (the MG-SPA's policies are products); flagged in the result otherwise
        # (its gap is not folded into max_stage_gap: with product_loss > 0 it is that loss, reported apart)
        sol = self.solver.solve(self.q, product=True)
        solves += 1
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        q_value = np.stack([self._stage_value(sol, x) for x in range(game.num_states)], axis=1)
        if sol.formulation == "per_state":
            # not an MG-SPA policy: evaluate the state-aware table as is, no exploitability
            policy_value = evaluate_policy(game, sol.team_table, sol.adversary_joint)
            expl = {"per_state": {}, "initial": {}, "value": policy_value}
        else:
            expl = exploitability(game, sol.agent_policies, sol.adversary_policies)
            policy_value = expl["value"]
        return RMAQResult(
            q=self.q.copy(),
            stage=sol,
            q_value=q_value,
            policy_value=policy_value,
            exploitability=expl,
            steps=steps,
            wall_seconds=wall,
            cpu_seconds=cpu,
            steps_to_within=steps_to_within,
            within_tol=self.within_tol,
            reference_value=self.reference_value,
            max_stage_gap=float(max_gap),
            lp_calls=int(self.solver.lp_calls),
            stage_solves=solves,
            history={"q_value": np.array(hist_q)},
        )


def robust_value_iteration(
    game: TabularMGSPA, *, formulation: str = "regret", tol: float = 1e-8, max_iter: int = 20000
) -> tuple[np.ndarray, StageSolution, int]:
    """Model-based fixed point of the stage operator: ``v <- stage value of q = r + γ P v``.

    Returns ``(v (N, S), the stage solution at the fixed point, iterations)``. The same stage games
    as RMAQ; used for ṽ* (the reference RMAQ's Q-values should reach). Raises ``RuntimeError`` if it
    does not converge within ``max_iter``.

    Examples:
        >>> from torchrl_mgspa.envs.tabular import two_player_game
        >>> v, sol, _ = robust_value_iteration(two_player_game(), tol=1e-6)
        >>> np.round(v, 4).tolist()
        [[50.0, 50.0], [50.0, 50.0]]
    """
    solver = StageGameSolver(game, formulation=formulation)
    n, n_s = game.num_agents, game.num_states
    v = np.zeros((n, n_s))
    r, P, g = game.reward, game.transition, game.gamma
    for it in range(1, max_iter + 1):
        q = r + g * np.einsum("sabt,it->isab", P, v)
        sol = solver.solve(q)
        new = np.tile(sol.state_values, (n, 1))
        if np.abs(new - v).max() <= tol * max(1.0, np.abs(new).max()) * (1 - g):
            return new, sol, it
        v = new
    raise RuntimeError(f"robust value iteration did not converge in {max_iter} iterations")
