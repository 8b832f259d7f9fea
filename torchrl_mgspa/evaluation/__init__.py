"""Evaluation: the paper's test protocol under fixed and trained attacks (:func:`evaluate`), and the
worst-case attacks within the same ε-set (:mod:`torchrl_mgspa.evaluation.attacks`)."""

from torchrl_mgspa.evaluation.protocol import (
    ATTACK_CHOICES,
    PAPER_ATTACKS,
    WORST_CASE_ATTACKS,
    LoadedRun,
    evaluate,
    load_run,
    play_episodes,
    team_returns,
)

__all__ = ["ATTACK_CHOICES", "PAPER_ATTACKS", "WORST_CASE_ATTACKS", "LoadedRun", "evaluate", "load_run", "play_episodes",
           "team_returns"]
