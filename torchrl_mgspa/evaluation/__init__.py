"""Evaluation: the paper's test protocol under fixed and trained attacks (:func:`evaluate`)."""

from torchrl_mgspa.evaluation.protocol import ATTACK_CHOICES, LoadedRun, evaluate, load_run

__all__ = ["ATTACK_CHOICES", "LoadedRun", "evaluate", "load_run"]
