"""torchrl Transforms of an MG-SPA: the state-perturbation channel and history stacking."""

from __future__ import annotations

from torchrl_mgspa.transforms.history import history_transform
from torchrl_mgspa.transforms.state_perturbation import (
    ATTACKS,
    FORMATS,
    SharedAdversaryEnvFactory,
    StatePerturbation,
    share_adversaries,
)

__all__ = ["ATTACKS", "FORMATS", "SharedAdversaryEnvFactory", "StatePerturbation", "history_transform", "share_adversaries"]
