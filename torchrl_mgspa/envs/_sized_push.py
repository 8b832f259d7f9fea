"""Keep away (simple_push) with configurable team sizes, for the ``ka+`` scenario.

Neither mpe2 nor VMAS lets simple_push be sized: both hard-code one MPE adversary agent and one good
agent. Their observation and reward code already loops over all agents, so overriding ``make_world``
is all a larger team needs; everything else is inherited unchanged. The number of landmarks stays 2
because both libraries colour landmark ``i`` through channel ``i + 1`` of an RGB vector.

Observation sizes grow with the team: an MPE adversary agent sees ``2 + 2*2 + 2*(n - 1)`` features,
a good agent ``2 + 2 + 3 + 2*2 + 2*3 + 2*(n - 1)``, with ``n`` agents in all.
"""

from __future__ import annotations

from gymnasium.utils import EzPickle
from mpe2._mpe_utils.simple_env import SimpleEnv, make_env
from mpe2.simple_push.simple_push import ExtendedAgent, ExtendedLandmark, ExtendedWorld
from mpe2.simple_push.simple_push import Scenario as _Mpe2PushScenario
from pettingzoo.utils.conversions import parallel_wrapper_fn

__all__ = ["raw_env", "env", "parallel_env", "make_vmas_scenario"]

_NUM_LANDMARKS = 2


def _check_sizes(num_good: int, num_adversaries: int) -> None:
    for name, value in (("num_good", num_good), ("num_adversaries", num_adversaries)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


class _SizedPushScenario(_Mpe2PushScenario):
    def __init__(self, num_good: int, num_adversaries: int) -> None:
        super().__init__()
        _check_sizes(num_good, num_adversaries)
        self.num_good = num_good
        self.num_adversaries = num_adversaries

    def make_world(self) -> ExtendedWorld:
        # Same as mpe2's simple_push make_world with the two team sizes as parameters.
        world = ExtendedWorld()
        world.dim_c = 2
        n = self.num_good + self.num_adversaries
        world.agents = [ExtendedAgent() for _ in range(n)]
        for i, agent in enumerate(world.agents):
            agent.adversary = i < self.num_adversaries
            agent.name = f"adversary_{i}" if agent.adversary else f"agent_{i - self.num_adversaries}"
            agent.collide = True
            agent.silent = True
        world.landmarks = [ExtendedLandmark() for _ in range(_NUM_LANDMARKS)]
        for i, landmark in enumerate(world.landmarks):
            landmark.name = "landmark %d" % i
            landmark.collide = False
            landmark.movable = False
        return world


class raw_env(SimpleEnv, EzPickle):
    """mpe2's simple_push_v3 with ``num_good`` good agents and ``num_adversaries`` MPE adversary agents."""

    def __init__(
        self,
        num_good: int = 1,
        num_adversaries: int = 1,
        max_cycles: int = 25,
        continuous_actions: bool = False,
        render_mode: str | None = None,
        dynamic_rescaling: bool = True,
        benchmark_data: bool = False,
    ) -> None:
        EzPickle.__init__(
            self,
            num_good=num_good,
            num_adversaries=num_adversaries,
            max_cycles=max_cycles,
            continuous_actions=continuous_actions,
            render_mode=render_mode,
            dynamic_rescaling=dynamic_rescaling,
            benchmark_data=benchmark_data,
        )
        scenario = _SizedPushScenario(num_good, num_adversaries)
        world = scenario.make_world()
        SimpleEnv.__init__(
            self,
            scenario=scenario,
            world=world,
            render_mode=render_mode,
            max_cycles=max_cycles,
            continuous_actions=continuous_actions,
            dynamic_rescaling=dynamic_rescaling,
            benchmark_data=benchmark_data,
        )
        self.metadata["name"] = "simple_push_sized"


env = make_env(raw_env)
parallel_env = parallel_wrapper_fn(env)


def make_vmas_scenario():
    """A VMAS simple_push scenario whose ``make_world`` takes ``num_good`` and ``num_adversaries``."""
    # vmas is optional: import it only when the VMAS backend is asked for.
    from vmas.scenarios.mpe.simple_push import Scenario as _VmasPushScenario
    from vmas.simulator.core import Agent, Landmark, World
    from vmas.simulator.utils import ScenarioUtils

    class VmasSizedPushScenario(_VmasPushScenario):
        def make_world(self, batch_dim, device, **kwargs):
            num_good = kwargs.pop("num_good", 1)
            num_adversaries = kwargs.pop("num_adversaries", 1)
            ScenarioUtils.check_kwargs_consumed(kwargs)
            _check_sizes(num_good, num_adversaries)
            world = World(batch_dim=batch_dim, device=device)
            for i in range(num_good + num_adversaries):
                adversary = i < num_adversaries
                name = f"adversary_{i}" if adversary else f"agent_{i - num_adversaries}"
                world.add_agent(Agent(name=name, collide=True, adversary=adversary))
            for i in range(_NUM_LANDMARKS):
                world.add_landmark(Landmark(name=f"landmark {i}", collide=False))
            return world

    return VmasSizedPushScenario()
