"""MG-SPA particle environments: the scenario table and one factory for the mpe2 and VMAS backends.

The groups these environments create (``"adversary"``, ``"agent"``, ...) are mpe2's own teams; MPE's
"adversary" agents are not the paper's state adversaries (see :mod:`torchrl_mgspa`).
"""

from torchrl_mgspa.envs.factory import BACKENDS, group_map_from_names, make_env
from torchrl_mgspa.envs.group_done import GroupDone
from torchrl_mgspa.envs.info import GroupInfo, groups_of, scenario_info
from torchrl_mgspa.envs.scenarios import SCENARIOS, ScenarioSpec, list_scenarios, resolve_scenario

__all__ = [
    "BACKENDS",
    "GroupDone",
    "GroupInfo",
    "SCENARIOS",
    "ScenarioSpec",
    "group_map_from_names",
    "groups_of",
    "list_scenarios",
    "make_env",
    "resolve_scenario",
    "scenario_info",
]
