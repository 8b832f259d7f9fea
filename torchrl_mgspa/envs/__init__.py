"""MG-SPA environments: the particle-env scenario table and one factory for the mpe2 and VMAS
backends (:func:`make_env`), and finite MG-SPAs for RMAQ (:mod:`torchrl_mgspa.envs.tabular`).

The groups these environments create (``"adversary"``, ``"agent"``, ...) are mpe2's own teams; MPE's
"adversary" agents are not the paper's state adversaries (see :mod:`torchrl_mgspa`).

Names are imported lazily (PEP 562): the scenario table and the tabular games do not need torchrl's
env stack, which costs seconds to import on a small CPU machine.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "BACKENDS": "factory",
    "group_map_from_names": "factory",
    "make_env": "factory",
    "MPE2VecEnv": "mpe2_vec",
    "DirectVmasWrapper": "vmas_direct",
    "GroupDone": "group_done",
    "GroupInfo": "info",
    "groups_of": "info",
    "scenario_info": "info",
    "SCENARIOS": "scenarios",
    "ScenarioSpec": "scenarios",
    "list_scenarios": "scenarios",
    "resolve_scenario": "scenarios",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'torchrl_mgspa.envs' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"torchrl_mgspa.envs.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:  # for type checkers and IDEs
    from torchrl_mgspa.envs.factory import BACKENDS, group_map_from_names, make_env
    from torchrl_mgspa.envs.group_done import GroupDone
    from torchrl_mgspa.envs.info import GroupInfo, groups_of, scenario_info
    from torchrl_mgspa.envs.mpe2_vec import MPE2VecEnv
    from torchrl_mgspa.envs.vmas_direct import DirectVmasWrapper
    from torchrl_mgspa.envs.scenarios import SCENARIOS, ScenarioSpec, list_scenarios, resolve_scenario
