"""The scenario table: the paper's short names mapped to mpe2 modules and their VMAS ports.

The paper (He et al., TMLR 2023, experiment sections) names its multi-agent particle environments by
short codes. Each code resolves to one mpe2 module with keyword arguments and, where VMAS ports the
same task, to the VMAS scenario name with the keyword arguments that give the same team sizes.

Any mpe2 module name (``"simple_crypto_v3"``, ``"simple_world_comm_v3"``, ...) is accepted as well;
its keyword arguments are then the module's own.

mpe2 versions its modules and renames them when a task's behaviour changes (mpe2 1.2 made
``simple_spread_v3`` into ``simple_spread_v4`` and ``simple_tag_v3`` into ``simple_tag_v4``: success
on the last cycle now terminates instead of truncating, and new partial-observability options; the
defaults' dynamics, rewards and observations are unchanged). The table therefore names each task's
module WITHOUT its version suffix, resolved to the installed mpe2's version by
:func:`mpe2_module_name`; an explicit versioned name is taken as written and must be installed.

Naming: the groups these environments create (``"adversary"``, ``"agent"``, ...) are mpe2's own
teams. MPE's "adversary" agents (predators, the deceiving team) are NOT the paper's state adversaries;
every MPE agent of every group gets its own state adversary elsewhere in this package.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import pkgutil
import re
from types import MappingProxyType
from typing import Any, Mapping

__all__ = ["ScenarioSpec", "SCENARIOS", "canonical_scenario", "list_scenarios", "mpe2_module_name", "resolve_scenario",
           "vmas_scenario_names"]


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    """One named scenario.

    Args:
        name: the short name (``"cn"``) or, for a scenario built from a bare module name, that name.
        description: what the task is, in a few words.
        mpe2_module: the module providing ``parallel_env``: a bare name without a version suffix
            (``"simple_spread"``) is the installed mpe2's version of it (:func:`mpe2_module_name`),
            a versioned bare name (``"simple_spread_v3"``) is looked up under ``mpe2.`` as is, a
            dotted name is imported as is (used for ``ka+``, which mpe2 cannot size).
        mpe2_kwargs: keyword arguments of ``parallel_env`` (besides ``continuous_actions`` and
            ``max_cycles``, which :func:`~torchrl_mgspa.envs.make_env` sets).
        vmas_scenario: the VMAS scenario (a name under ``vmas.scenarios``, or a dotted
            ``"module:factory"`` path to a callable returning a
            :class:`vmas.simulator.scenario.BaseScenario`), or ``None``
            when VMAS has no port.
        vmas_kwargs: the VMAS scenario's keyword arguments giving the same team sizes.
        based_on: for a scenario built from a subclass (``ka+``), the mpe2 module it extends (named
            as :attr:`mpe2_module` is).
    """

    name: str
    description: str
    mpe2_module: str
    mpe2_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    vmas_scenario: str | None = None
    vmas_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    based_on: str | None = None

    @property
    def mpe2_module_name(self) -> str:
        """:attr:`mpe2_module` with the installed mpe2's version suffix (dotted paths as they are)."""
        if not self.mpe2_module:
            raise ValueError(f"scenario {self.name!r} is a VMAS scenario without an mpe2 version; use backend='vmas'")
        return mpe2_module_name(self.mpe2_module)

    @property
    def based_on_name(self) -> str | None:
        """:attr:`based_on` with the installed mpe2's version suffix, or None."""
        return None if self.based_on is None else mpe2_module_name(self.based_on)

    @property
    def mpe2_module_path(self) -> str:
        """The importable module path of :attr:`mpe2_module`."""
        name = self.mpe2_module_name
        return name if "." in name else f"mpe2.{name}"


_SIZED_PUSH = "torchrl_mgspa.envs._sized_push"

# Team sizes of the "+" variants: roughly double the paper's version of each task. For cn+ and pd+
# mpe2's own size argument N does it; simple_push has no size argument in mpe2 or VMAS, so ka+ uses
# the small subclass in envs/_sized_push.py (same observations and rewards, more agents per team).
_TABLE = (
    ScenarioSpec("cc", "cooperative communication (each agent's goal is known only by the other)",
                 "simple_reference", {}, "simple_reference", {}),
    ScenarioSpec("nc", "navigate communication (speaker-listener)",
                 "simple_speaker_listener", {}, "simple_speaker_listener", {}),
    ScenarioSpec("cn", "cooperative navigation, 3 agents, 3 landmarks",
                 "simple_spread", {"N": 3}, "simple_spread", {"n_agents": 3}),
    ScenarioSpec("cn+", "cooperative navigation, 6 agents, 6 landmarks",
                 "simple_spread", {"N": 6}, "simple_spread", {"n_agents": 6}),
    # mpe2's N counts the good agents (one MPE adversary agent is added); VMAS's n_agents counts all.
    ScenarioSpec("pd", "physical deception, 1 MPE adversary agent, 2 good agents",
                 "simple_adversary", {"N": 2}, "simple_adversary", {"n_agents": 3, "n_adversaries": 1}),
    ScenarioSpec("pd+", "physical deception, 1 MPE adversary agent, 4 good agents, 4 landmarks",
                 "simple_adversary", {"N": 4}, "simple_adversary", {"n_agents": 5, "n_adversaries": 1}),
    ScenarioSpec("ka", "keep away, 1 MPE adversary agent, 1 good agent",
                 "simple_push", {}, "simple_push", {}),
    ScenarioSpec("ka+", "keep away, 2 MPE adversary agents, 2 good agents",
                 _SIZED_PUSH, {"num_good": 2, "num_adversaries": 2},
                 f"{_SIZED_PUSH}:make_vmas_scenario", {"num_good": 2, "num_adversaries": 2},
                 based_on="simple_push"),
    ScenarioSpec("pp", "predator prey, 3 predators (MPE adversary agents), 1 prey, 2 obstacles",
                 "simple_tag", {}, "simple_tag", {}),
    ScenarioSpec("pp+", "predator prey, 6 predators (MPE adversary agents), 2 prey, 4 obstacles",
                 "simple_tag", {"num_good": 2, "num_adversaries": 6, "num_obstacles": 4},
                 "simple_tag", {"num_good_agents": 2, "num_adversaries": 6, "num_landmarks": 4}),
)

#: short name -> :class:`ScenarioSpec` (read-only)
SCENARIOS: Mapping[str, ScenarioSpec] = MappingProxyType({s.name: s for s in _TABLE})

# mpe2 modules that VMAS ports under the name without the version suffix.
_VMAS_PORTS = frozenset({
    "simple", "simple_adversary", "simple_crypto", "simple_push", "simple_reference",
    "simple_speaker_listener", "simple_spread", "simple_tag", "simple_world_comm",
})

_MODULE_RE = re.compile(r"^[a-z][a-z0-9_]*_v[0-9]+$")


@functools.lru_cache(maxsize=None)
def _installed_mpe2_modules() -> tuple[str, ...]:
    """The versioned scenario modules of the installed mpe2 (without importing it: mpe2 1.2's
    ``__init__`` imports every environment)."""
    spec = importlib.util.find_spec("mpe2")
    if spec is None or not spec.submodule_search_locations:
        raise ValueError("the mpe2 backend needs the mpe2 package (pip install 'mpe2>=1.1')")
    return tuple(sorted(m.name for m in pkgutil.iter_modules(spec.submodule_search_locations)
                        if _MODULE_RE.match(m.name)))


def _version_of(name: str) -> int:
    return int(name.rsplit("_v", 1)[1])


def _installed_versions(base: str) -> list[str]:
    """The installed mpe2 modules named ``<base>_v<N>``."""
    return [m for m in _installed_mpe2_modules() if m.rsplit("_v", 1)[0] == base]


def mpe2_module_name(name: str) -> str:
    """The installed mpe2 module for ``name``.

    Args:
        name: a module name without a version suffix (``"simple_spread"``: the installed mpe2's
            newest version of it, e.g. ``"simple_spread_v3"`` under mpe2 1.1 and ``"simple_spread_v4"``
            under 1.2), a versioned name (returned as is) or a dotted import path (returned as is).

    Raises:
        ValueError: mpe2 is not installed or has no version of ``name``.

    Examples:
        >>> mpe2_module_name("simple_push")
        'simple_push_v3'
    """
    if "." in name or _MODULE_RE.match(name):
        return name
    versions = _installed_versions(name)
    if not versions:
        raise ValueError(f"the installed mpe2 has no module {name}_v<N>; its modules are "
                         f"{', '.join(_installed_mpe2_modules())}")
    return max(versions, key=_version_of)


@functools.lru_cache(maxsize=None)
def vmas_scenario_names() -> tuple[str, ...]:
    """The scenarios of the installed VMAS (its ``scenarios/`` tree, as ``vmas.make_env`` finds them),
    without importing it (VMAS imports torch); empty when VMAS is not installed."""
    spec = importlib.util.find_spec("vmas")
    if spec is None or not spec.submodule_search_locations:
        return ()
    import os

    names = set()
    for loc in spec.submodule_search_locations:
        for dirpath, _, files in os.walk(os.path.join(loc, "scenarios")):
            names.update(f[:-3] for f in files if f.endswith(".py") and not f.startswith("_"))
    return tuple(sorted(names))


def canonical_scenario(scenario: str, backend: str = "mpe2") -> str:
    """The name a run stores for ``scenario``: short names and module names in lower case, without
    surrounding spaces (``"CN"`` -> ``"cn"``), after checking that ``backend`` has the scenario."""
    return resolve_scenario(scenario, backend=backend).name


def list_scenarios() -> list[str]:
    """The short names of the named scenarios, in table order."""
    return list(SCENARIOS)


def resolve_scenario(scenario: str, backend: str | None = None) -> ScenarioSpec:
    """Resolve a short name, an mpe2 module name or (VMAS) a VMAS scenario to a :class:`ScenarioSpec`.

    Args:
        scenario: a short name from :data:`SCENARIOS` (``"cn"``, ``"pp+"``, ...), an mpe2 module name
            such as ``"simple_crypto_v3"``, or with ``backend="vmas"`` any scenario of the installed
            VMAS (``"navigation"``, ``"balance"``: :func:`vmas_scenario_names`); case-insensitive.
        backend: ``"mpe2"``, ``"vmas"`` or ``None`` (the mpe2 names; backend-specific checks are
            left to :func:`~torchrl_mgspa.envs.make_env`).

    Raises:
        ValueError: ``scenario`` is none of these (the message lists the backend's names).

    Examples:
        >>> resolve_scenario("cn").mpe2_module  # the installed mpe2's simple_spread_v*
        'simple_spread'
        >>> resolve_scenario("simple_crypto_v3").vmas_scenario
        'simple_crypto'
    """
    if not isinstance(scenario, str):
        raise ValueError(f"scenario must be a string, got {type(scenario).__name__}")
    key = scenario.strip().lower()
    if key in SCENARIOS:
        return SCENARIOS[key]
    if backend == "vmas":
        if key in vmas_scenario_names():
            # VMAS's own scenario (an mpe2 module name without its version is VMAS's port of it)
            return ScenarioSpec(key, f"VMAS scenario {key}", key if key in _VMAS_PORTS else "", {}, key, {})
        if _MODULE_RE.match(key) and key.rsplit("_v", 1)[0] in _VMAS_PORTS:
            base = key.rsplit("_v", 1)[0]
            return ScenarioSpec(key, f"mpe2 module {key}", key, {}, base, {})
        vmas_names = vmas_scenario_names()
        listed = (f"any VMAS scenario: {', '.join(vmas_names)}" if vmas_names
                  else "VMAS's own scenarios once vmas is installed (pip install torchrl_mgspa[vmas])")
        raise ValueError(f"unknown scenario {scenario!r} for backend 'vmas': allowed are the short names "
                         f"{', '.join(SCENARIOS)} and {listed}")
    hint = ""
    if key in vmas_scenario_names():
        hint = f" ({key!r} is a VMAS scenario: add --backend vmas / backend='vmas')"
    if _MODULE_RE.match(key):
        base = key.rsplit("_v", 1)[0]
        if importlib.util.find_spec(f"mpe2.{key}") is not None:
            return ScenarioSpec(key, f"mpe2 module {key}", key, {},
                                base if base in _VMAS_PORTS else None, {})
        others = _installed_versions(base)
        if others:  # e.g. simple_spread_v3 asked for under mpe2 1.2, which has simple_spread_v4
            hint = f" (the installed mpe2 has {', '.join(others)} instead)"
    raise ValueError(
        f"unknown scenario {scenario!r}{hint}: allowed short names are {', '.join(SCENARIOS)}; "
        "any installed mpe2 module name (e.g. 'simple_crypto_v3', 'simple_world_comm_v3') is accepted too"
    )
