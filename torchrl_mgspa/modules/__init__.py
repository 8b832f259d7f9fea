"""Tensordict modules: the state adversaries (paper's ĩ), agent actors and centralised critics.

Each file exports its own names; add a file's names here with one import line and its ``__all__`` entries.
"""

from __future__ import annotations

from torchrl_mgspa.modules.actors import GroupSpec, group_specs, make_actors, make_collector_policy, make_exploration
from torchrl_mgspa.modules.adversary import StateAdversary, make_state_adversaries
from torchrl_mgspa.modules.critics import CentralisedCritic, make_critics

__all__ = [
    "CentralisedCritic",
    "GroupSpec",
    "StateAdversary",
    "group_specs",
    "make_actors",
    "make_collector_policy",
    "make_critics",
    "make_exploration",
    "make_state_adversaries",
]
