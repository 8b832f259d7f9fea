"""Tensordict modules: the state adversaries (paper's ĩ), agent actors and centralised critics.

Each file exports its own names; add a file's names here with one import line and its ``__all__`` entries.
"""

from __future__ import annotations

from torchrl_mgspa.modules.adversary import StateAdversary, make_state_adversaries

__all__ = [
    "StateAdversary",
    "make_state_adversaries",
]
