"""Tabular robust multi-agent Q-learning (RMAQ) for finite MG-SPAs.

* :mod:`~torchrl_mgspa.rmaq.stage`: the stage game over all true states with observation-based
  policies, solved exactly (HiGHS) for shared rewards, with its exploitability;
* :mod:`~torchrl_mgspa.rmaq.matrix_game`: the certified zero-sum matrix-game solver under it;
* :mod:`~torchrl_mgspa.rmaq.learner`: the RMAQ update (paper eq. ``def_qlearning``) and robust value
  iteration (the model-based fixed point, ṽ*);
* :mod:`~torchrl_mgspa.rmaq.evaluation`: exact policy evaluation, best responses of agents (stochastic
  memoryless deviations, certified by branch and bound) and state adversaries, exploitability,
  attacked returns.

The finite games themselves (:class:`~torchrl_mgspa.envs.tabular.TabularMGSPA`, the paper's
two-player game, a torchrl env) live in :mod:`torchrl_mgspa.envs.tabular`. See docs/rmaq.md.
"""

from torchrl_mgspa.rmaq.evaluation import (
    SEARCHED,
    AgentBestResponse,
    adversary_best_response,
    agent_best_response,
    certified_agent_best_response,
    attacked_returns,
    evaluate_policy,
    exploitability,
)
from torchrl_mgspa.rmaq.learner import EXPLORATIONS, PAPER_SETTINGS, RMAQ, STEP_SIZES, RMAQResult, robust_value_iteration
from torchrl_mgspa.rmaq.matrix_game import MatrixGameSolver, solve_matrix_game
from torchrl_mgspa.rmaq.stage import (
    FORMULATIONS,
    StageGameSolver,
    StageSolution,
    joint_adversary,
    product_team_table,
    solve_stage_game,
)

__all__ = [
    "AgentBestResponse",
    "EXPLORATIONS",
    "FORMULATIONS",
    "MatrixGameSolver",
    "PAPER_SETTINGS",
    "RMAQ",
    "RMAQResult",
    "SEARCHED",
    "STEP_SIZES",
    "StageGameSolver",
    "StageSolution",
    "adversary_best_response",
    "agent_best_response",
    "attacked_returns",
    "certified_agent_best_response",
    "evaluate_policy",
    "exploitability",
    "joint_adversary",
    "product_team_table",
    "robust_value_iteration",
    "solve_matrix_game",
    "solve_stage_game",
]
