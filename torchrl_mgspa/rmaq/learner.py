"""Robust multi-agent Q-learning (RMAQ, the paper's update ``def_qlearning``) and robust value iteration.

RMAQ update, for every agent ``i``, at the visited ``(s_t, a_t, b_t)``::

    q^i(s_t, a_t, b_t) <- (1 − α) q^i(s_t, a_t, b_t)
                          + α [r^i_t + γ Σ_{a', b'} π*(a' | s̃_{t+1}) ρ*(b' | s_{t+1}) q^i(s_{t+1}, a', b')]

where ``(π*, ρ*)`` solves the stage game built on ``q`` (:mod:`torchrl_mgspa.rmaq.stage`; the
stage game is re-solved after every update, exactly and certified). Episodes of ``episode_length``
steps start from ``game.initial``; the last step of an episode still bootstraps (time limit, not
termination).

Step size ``α`` (``step_size``), with ``n = n(s, a, b)`` the visit count after this visit:

* ``"rescaled"`` (default): ``α = 1 / (1 + (1 − γ)(n − 1))``, the "rescaled linear" schedule of
  Q-learning theory (Wainwright 2019; Li et al. 2020, asynchronous Q-learning). It is 1 on the first
  visit and ~``1 / ((1 − γ) n)`` later, so ``Σ α = ∞`` and ``Σ α² < ∞`` (Robbins-Monro) while the
  early updates are not wasted on a target that is mostly the initial ``q = 0``. With ``omega`` < 1 it
  is raised to that power (slower decay).
* ``"polynomial"``: ``α = 1 / n^ω`` (``omega`` in (1/2, 1]; Even-Dar & Mansour 2003).
* ``"constant"``: ``α = lr`` (the paper: 0.1). With γ = 0.99 each visit closes only ``α(1 − γ)``
  = 0.1% of the distance to the fixed point: the Q-values are still at about 10 of 50 after the
  paper's 7500 steps.

Behaviour (``exploration``): with probability ``explore`` a step is exploratory, otherwise the
adversaries sample ``b ~ ρ*(· | s)`` and the agents ``a^i ~ π*^i(· | f(s, b^ĩ))``. An exploratory
step is, with ``"balanced"`` (default), the least-visited allowed joint ``(a, b)`` at the current
state (ties broken at random), and with ``"uniform"`` (the paper's reading) a uniformly random one.
Both visit every ``(s, a, b)`` infinitely often (the paper's Assumption); balancing keeps the visit
counts of a state's entries within one of each other, so the entries' step sizes and lags agree and
the stage game is not biased by which entry happened to be updated last.

Stopping rule (:meth:`RMAQ.run` with ``target_exploitability``): every ``check_every`` steps the
policy the run would return is evaluated exactly in the MG-SPA and every player's best-response gain
is measured (:func:`~torchrl_mgspa.rmaq.evaluation.exploitability`: stochastic memoryless agent
deviations, certified); the run stops at the first check where the largest gain is at most the
target, and returns exactly that policy.

Two different numbers come out and must not be confused:

* ``q_value``: ``E_{π*, ρ*}[q(s, a, b)]``, the value the learned Q-table claims;
* ``policy_value``: the EXACT value of the learned joint policy in the MG-SPA (a linear solve).

With the paper's ``lr = 0.1`` and ``γ = 0.99`` the first converges slowly (each update moves an
entry 10% towards a target that itself lags), while the learned policy's value can be right long
before (its exploitability is not: docs/rmaq.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from torchrl_mgspa.envs.tabular import TabularMGSPA
from torchrl_mgspa.rmaq.evaluation import evaluate_policy, exploitability
from torchrl_mgspa.rmaq.stage import StageGameSolver, StageSolution, joint_adversary, product_team_table

__all__ = ["EXPLORATIONS", "PAPER_SETTINGS", "RMAQ", "RMAQResult", "STEP_SIZES", "robust_value_iteration"]

STEP_SIZES = ("rescaled", "polynomial", "constant")
EXPLORATIONS = ("balanced", "uniform")
#: the paper's setting (appendix "Training procedure": lr 0.1, 400 episodes x 25 steps, reported at
#: about 7000 steps); the exploration is not specified there, uniform is our reading
PAPER_SETTINGS = {"step_size": "constant", "lr": 0.1, "exploration": "uniform", "explore": 1.0, "steps": 7500}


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
    #: the stopping rule: target (None: run all steps), whether a check met it, and every check
    #: as ``{"step", "max_exploitability", "wall_seconds"}``
    target_exploitability: float | None = None
    target_reached: bool = False
    checks: list = field(default_factory=list)
    schedule: dict = field(default_factory=dict)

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
        ex = self.exploitability
        return {
            "policy_value": {f"agent_{i}": per_state(self.policy_value[i]) for i in range(n)},
            "q_value": {f"agent_{i}": per_state(self.q_value[i]) for i in range(n)},
            # per player: max over states of the best-response gain; for agents the certified UPPER
            # bound over stochastic memoryless deviations (what is searched: exploitability_searched)
            "exploitability": ex["per_state"],
            "exploitability_lower": ex.get("per_state_lower", {}),
            "exploitability_initial": ex["initial"],
            "exploitability_searched": ex.get("searched"),
            "exploitability_tol": ex.get("tol"),
            "max_exploitability": max(ex["per_state"].values()) if ex["per_state"] else None,
            "best_deviations": {k: np.asarray(p).tolist() for k, p in ex.get("deviations", {}).items()},
            "target_exploitability": self.target_exploitability,
            "target_reached": self.target_reached,
            "checks": self.checks,
            "schedule": self.schedule,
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
        lr: step size ``α`` in ``(0, 1]`` of ``step_size="constant"`` (paper: 0.1).
        episode_length: steps per episode (paper: 25).
        explore: probability of an exploratory joint ``(a, b)`` at a step, in ``[0, 1]``.
        formulation: stage-game formulation (see :mod:`torchrl_mgspa.rmaq.stage`; default ``"regret"``).
        seed: seed of the run's generator.
        reference_value: ``(N, S)`` target values (e.g. ṽ* from :func:`robust_value_iteration`): the
            run records the first step after which ``q_value`` stays... is within ``within_tol``
            (relative) of it in every state, for every agent.
        within_tol: relative tolerance for ``steps_to_within`` (default 1%).
        log_fn: called with one ``dict`` per episode (``episode``, ``step``, ``episode_reward`` per
            agent, ``q_value`` per agent and state, ``max_stage_gap``, ``lp_calls``, ``wall_seconds``,
            and ``max_exploitability`` when a stopping-rule check ran in that episode).
        step_size: one of :data:`STEP_SIZES` (module docstring; default ``"rescaled"``).
        omega: exponent of ``"polynomial"`` (in (1/2, 1]) and ``"rescaled"`` (in (0, 1]).
        exploration: one of :data:`EXPLORATIONS` (default ``"balanced"``).

    ``RMAQ(game, **{k: v for k, v in PAPER_SETTINGS.items() if k != "steps"})`` is the paper's setting.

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
        step_size: str = "rescaled",
        omega: float = 1.0,
        exploration: str = "balanced",
    ) -> None:
        if not isinstance(game, TabularMGSPA):
            raise ValueError(f"game must be a TabularMGSPA, got {type(game).__name__}")
        if not (0.0 < float(lr) <= 1.0):
            raise ValueError(f"lr must be in (0, 1], got {lr!r}")
        if not (0.0 <= float(explore) <= 1.0):
            raise ValueError(f"explore must be in [0, 1], got {explore!r}")
        if step_size not in STEP_SIZES:
            raise ValueError(f"step_size must be one of {STEP_SIZES}, got {step_size!r}")
        if exploration not in EXPLORATIONS:
            raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {exploration!r}")
        lo_omega = 0.5 if step_size == "polynomial" else 0.0
        if not (lo_omega < float(omega) <= 1.0):
            raise ValueError(f"omega must be in ({lo_omega:g}, 1] for step_size={step_size!r}, got {omega!r}")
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
        self.step_size = step_size
        self.omega = float(omega)
        self.exploration = exploration
        self._joint_allowed = game.joint_allowed()
        self.q = np.zeros((game.num_agents, game.num_states, game.num_joint_actions, game.num_joint_perturbations))
        #: visit counts of (s, a, b); disallowed b stay at 0
        self.visits = np.zeros(self.q.shape[1:], dtype=np.int64)
        #: steps over every run() call (the checks of the stopping rule are placed on it)
        self.total_steps = 0
        self._allowed_b = [np.flatnonzero(m[s]) for m in game.allowed for s in range(game.num_states)]

    def _stage_value(self, sol: StageSolution, s: int) -> np.ndarray:
        """``Σ_{a,b} π*(a | s̃) ρ*(b | s) q^i(s, a, b)`` for every agent, with the solved (correlated) policy."""
        Tsb = sol.team_table[s][self.solver.obs_joint[s]]  # (B, A)
        w = sol.adversary_joint[s][:, None] * Tsb
        return np.einsum("ba,iab->i", w, self.q[:, s])

    def _alpha(self, n_visits: int) -> float:
        if self.step_size == "constant":
            return self.lr
        if self.step_size == "polynomial":
            return 1.0 / float(n_visits) ** self.omega
        return 1.0 / (1.0 + (1.0 - self.game.gamma) * (n_visits - 1)) ** self.omega

    def schedule(self) -> dict:
        """The step size and behaviour, as reported in the result (``alpha`` in words)."""
        alpha = {
            "constant": f"{self.lr:g}",
            "polynomial": f"1 / n(s,a,b)^{self.omega:g}",
            "rescaled": "1 / (1 + (1 - gamma)(n(s,a,b) - 1))" + ("" if self.omega == 1.0 else f" ^ {self.omega:g}"),
        }[self.step_size]
        paper = (self.step_size, self.lr, self.exploration, self.explore) == tuple(
            PAPER_SETTINGS[k] for k in ("step_size", "lr", "exploration", "explore")
        )
        return {"step_size": self.step_size, "alpha": alpha, "lr": self.lr if self.step_size == "constant" else None,
                "omega": None if self.step_size == "constant" else self.omega, "exploration": self.exploration,
                "explore": self.explore, "episode_length": self.episode_length, "paper_settings": paper}

    def _act(self, sol: StageSolution, s: int) -> tuple[int, int]:
        game, rng = self.game, self.rng
        n, n_s = game.num_agents, game.num_states
        if self.exploration == "balanced" and rng.random() < self.explore:
            vis = np.where(self._joint_allowed[s][None, :], self.visits[s], np.iinfo(np.int64).max)
            cand = np.argwhere(vis == vis.min())
            ja, jb = cand[int(rng.integers(len(cand)))]
            return int(ja), int(jb)
        if self.exploration == "uniform" and rng.random() < self.explore:
            b = [int(rng.choice(self._allowed_b[i * n_s + s])) for i in range(n)]
            a = [int(rng.integers(na)) for na in game.action_sizes]
        else:
            rho = sol.adversary_joint[s]
            jb = int(rng.choice(len(rho), p=rho / rho.sum()))
            probs = sol.team_table[s][self.solver.obs_joint[s, jb]]
            ja = int(rng.choice(len(probs), p=probs / probs.sum()))
            return ja, jb
        return int(np.ravel_multi_index(a, game.action_sizes)), int(np.ravel_multi_index(b, game.perturbation_sizes))

    def _final_policy(self) -> tuple[StageSolution, dict, np.ndarray]:
        """The policy a run reports and its exact evaluation: ``(solution, exploitability dict, values)``.

        The same stage game, refined to a product team strategy when an optimal one exists (the
        MG-SPA's policies are products); flagged in the result otherwise (its gap is not folded into
        max_stage_gap: with product_loss > 0 it is that loss, reported apart).
        """
        sol = self.solver.solve(self.q, product=True)
        if sol.formulation == "per_state":
            # not an MG-SPA policy: evaluate the state-aware table as is, no exploitability
            value = evaluate_policy(self.game, sol.team_table, sol.adversary_joint)
            return sol, {"per_state": {}, "initial": {}, "value": value}, value
        expl = exploitability(self.game, sol.agent_policies, sol.adversary_policies)
        return sol, expl, expl["value"]

    def run(
        self, steps: int = 7500, *, target_exploitability: float | None = None, check_every: int = 1000
    ) -> RMAQResult:
        """Run at most ``steps`` environment steps (one RMAQ update and one stage solve each).

        Args:
            steps: the step budget.
            target_exploitability: the stopping rule (module docstring): stop at the first check at
                which every player's best-response gain (stochastic memoryless agent deviations,
                certified upper bound; exact adversary best responses), maximised over states, is
                ``<= target_exploitability``. ``None``: run all ``steps``.
            check_every: steps between checks (counted over every ``run`` call of this learner), and a
                last check at the end of the budget is the final evaluation itself.
        """
        steps = _check_positive_int("steps", steps)
        check_every = _check_positive_int("check_every", check_every)
        if target_exploitability is not None:
            if isinstance(target_exploitability, bool) or not np.isfinite(target_exploitability) or target_exploitability < 0:
                raise ValueError(f"target_exploitability must be a finite number >= 0, got {target_exploitability!r}")
            if self.solver.formulation == "per_state":
                raise ValueError("target_exploitability needs an MG-SPA policy; formulation 'per_state' has none")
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
        checks: list = []
        final = None  # (solution, exploitability, values) of a check that met the target
        last_check = None
        t = 0
        for t in range(1, steps + 1):
            ja, jb = self._act(sol, s)
            r = game.reward[:, s, ja, jb]
            s_next = int(rng.choice(game.num_states, p=game.transition[s, ja, jb]))
            target = r + game.gamma * self._stage_value(sol, s_next)
            self.visits[s, ja, jb] += 1
            alpha = self._alpha(int(self.visits[s, ja, jb]))
            self.q[:, s, ja, jb] += alpha * (target - self.q[:, s, ja, jb])
            sol = self.solver.solve(self.q, changed_states=[s])
            solves += 1
            max_gap = max(max_gap, sol.gap)
            ep_reward += r
            self.total_steps += 1
            if self.reference_value is not None:
                qv = np.stack([self._stage_value(sol, x) for x in range(game.num_states)], axis=1)
                ok = np.all(np.abs(qv - self.reference_value) <= self.within_tol * np.abs(self.reference_value))
                if ok and inside_since is None:
                    inside_since = t
                elif not ok:
                    inside_since = None
            s = s_next
            if target_exploitability is not None and self.total_steps % check_every == 0 and t < steps:
                cand = self._final_policy()
                solves += 1
                gain = max(cand[1]["per_state"].values())
                last_check = gain
                checks.append({"step": t, "max_exploitability": gain, "wall_seconds": time.perf_counter() - t0})
                if gain <= target_exploitability:
                    final = cand
            if t % self.episode_length == 0 or final is not None:
                episode += 1
                qv = np.stack([self._stage_value(sol, x) for x in range(game.num_states)], axis=1)
                hist_q.append(qv)
                if self.log_fn is not None:
                    rec = {
                        "episode": episode,
                        "step": t,
                        "episode_reward": ep_reward.tolist(),
                        "q_value": qv.tolist(),
                        "stage_gap": float(sol.gap),
                        "max_stage_gap": float(max_gap),
                        "lp_calls": int(self.solver.lp_calls),
                        "wall_seconds": time.perf_counter() - t0,
                    }
                    if last_check is not None:
                        rec["max_exploitability"] = last_check
                        last_check = None
                    self.log_fn(rec)
                ep_reward = np.zeros(game.num_agents)
                s = int(rng.choice(game.num_states, p=game.initial))
            if final is not None:
                break
        steps_to_within = inside_since
        if final is None:
            final = self._final_policy()
            solves += 1
            if target_exploitability is not None:
                gain = max(final[1]["per_state"].values())
                checks.append({"step": t, "max_exploitability": gain, "wall_seconds": time.perf_counter() - t0})
        sol, expl, policy_value = final
        reached = target_exploitability is not None and max(expl["per_state"].values()) <= target_exploitability
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        q_value = np.stack([self._stage_value(sol, x) for x in range(game.num_states)], axis=1)
        return RMAQResult(
            q=self.q.copy(),
            stage=sol,
            q_value=q_value,
            policy_value=policy_value,
            exploitability=expl,
            steps=t,
            wall_seconds=wall,
            cpu_seconds=cpu,
            steps_to_within=steps_to_within,
            within_tol=self.within_tol,
            reference_value=self.reference_value,
            max_stage_gap=float(max_gap),
            lp_calls=int(self.solver.lp_calls),
            stage_solves=solves,
            history={"q_value": np.array(hist_q)},
            target_exploitability=None if target_exploitability is None else float(target_exploitability),
            target_reached=bool(reached),
            checks=checks,
            schedule=self.schedule(),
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
