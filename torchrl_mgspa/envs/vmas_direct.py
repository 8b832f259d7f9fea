"""``DirectVmasWrapper``: torchrl's :class:`~torchrl.envs.libs.vmas.VmasWrapper` with a leaner ``_step``.

VmasWrapper's step builds one TensorDict per agent, stacks them lazily, densifies the stack and
wraps it in another TensorDict, and reads ``continuous_actions`` / ``n_agents`` through
``EnvBase.__getattr__``, which lists ``dir()`` of the module on every look-up. For small
scenarios such as CN that bookkeeping is a large share of every step. This subclass steps
the same VMAS env with the same actions and writes the same entries (each group's observations and
rewards stacked along the agent dimension in one ``torch.stack``, the root ``done`` and a cloned
``terminated``, the agents' infos as VmasWrapper stacks them), all of it looked up once at
construction. Specs, resets, seeding and everything else are VmasWrapper's own.

Used only where it is provably the same computation (:meth:`DirectVmasWrapper._direct_plan`):
continuous actions, homogeneous groups, tensor (not dict) observation specs; otherwise every step
is VmasWrapper's. tests/test_vmas_direct.py compares it with VmasWrapper entry by entry, resets included.

The VMAS step itself runs under a torch-only copy of VMAS's random-state isolation where that is the
same thing (:func:`_lean_step_fn`). ``Environment.step`` is wrapped in VMAS's ``local_seed``,
which on every call saves the global torch, numpy AND Python random states, swaps VMAS's own in,
and swaps back afterwards; the numpy and Python halves copy each generator's whole state twice
a step, a noticeable part of a small scenario's step. Neither VMAS's
simulator nor its MPE scenarios (nor this package's sized push) draw from numpy or Python's
``random`` while stepping, so for them the numpy and Python halves of that swap restore exactly
what they saved; the torch half is kept as VMAS does it. Any other scenario steps through VMAS's own
wrapper.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any, Callable

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from torchrl.data import Composite
from torchrl.envs.libs.vmas import VmasWrapper

__all__ = ["DirectVmasWrapper"]


def _torch_only_rng_sources() -> tuple[str, ...]:
    """Source files (or folders, ending in the path separator) of the scenario classes whose step
    draws random numbers from torch only, none from numpy or Python's ``random``: VMAS's MPE ports
    and this package's sized push, the scenarios of ``torchrl_mgspa.envs.SCENARIOS``
    (tests/test_vmas_direct.py checks the random states around their steps). VMAS loads its
    scenarios from their files, without a module name, so the class's file is what identifies it."""
    import vmas

    from torchrl_mgspa.envs import _sized_push

    mpe = os.path.join(os.path.dirname(os.path.abspath(vmas.__file__)), "scenarios", "mpe") + os.sep
    return mpe, os.path.abspath(_sized_push.__file__)


def _scenario_draws_torch_only(scenario: Any) -> bool:
    """Whether every class of ``scenario``'s type below VMAS's ``BaseScenario`` has its code in
    :func:`_torch_only_rng_sources` (the files of the functions each class defines)."""
    try:
        from vmas.simulator.scenario import BaseScenario
    except ImportError:  # pragma: no cover - vmas is an optional dependency
        return False
    if not isinstance(scenario, BaseScenario):
        return False
    sources = _torch_only_rng_sources()
    for cls in type(scenario).__mro__:
        if cls is BaseScenario:
            return True
        for member in vars(cls).values():
            func = getattr(member, "__func__", member)  # staticmethod / classmethod
            code = getattr(func, "__code__", None)
            if code is None:
                continue
            path = os.path.abspath(code.co_filename)
            if not any(path.startswith(src) if src.endswith(os.sep) else path == src for src in sources):
                return False
    return False


def _vmas_step_parts() -> tuple[Callable, list] | None:
    """``(Environment.step without its local_seed wrapper, the random-state list local_seed swaps)``,
    read from VMAS's decorator; None if VMAS's step is not laid out as expected (then no lean step)."""
    try:
        from vmas.simulator.environment.environment import Environment
    except ImportError:  # pragma: no cover - vmas is an optional dependency
        return None
    step = Environment.__dict__.get("step")
    inner = getattr(step, "__wrapped__", None)
    cms = [c.cell_contents for c in (getattr(step, "__closure__", None) or ())
           if isinstance(c.cell_contents, contextlib._GeneratorContextManager)]
    if inner is None or len(cms) != 1 or not cms[0].args or cms[0].args[0] is not Environment.vmas_random_state:
        return None
    return inner, Environment.vmas_random_state


def _lean_step_fn(env: Any) -> Callable | None:
    """A function ``step(actions)`` equal to ``env.step(actions)`` with only the torch part of VMAS's
    random-state swap, or None where that is not provably the same (another scenario, a subclass
    overriding ``step``, an unexpected VMAS)."""
    parts = _vmas_step_parts()
    if parts is None:
        return None
    inner, state = parts
    from vmas.simulator.environment.environment import Environment

    if type(env).step is not Environment.step:
        return None
    if not _scenario_draws_torch_only(getattr(env, "scenario", None)):
        return None

    def step(actions):
        outer = torch.random.get_rng_state()
        torch.random.set_rng_state(state[0])
        try:
            return inner(env, actions)
        finally:
            # what local_seed does on leaving, for the torch state (numpy's and Python's were not touched)
            state[0] = torch.random.get_rng_state()
            torch.random.set_rng_state(outer)

    return step


class DirectVmasWrapper(VmasWrapper):
    """A :class:`~torchrl.envs.libs.vmas.VmasWrapper` whose ``_step`` is written for the common case
    (see the module docstring); constructed and used exactly like VmasWrapper.

    Examples:
        >>> import vmas
        >>> venv = vmas.make_env("simple_spread", num_envs=4, continuous_actions=True, seed=0)
        >>> env = DirectVmasWrapper(venv, categorical_actions=False)
        >>> env.rollout(3)["next", "agents", "reward"].shape
        torch.Size([4, 3, 3, 1])
    """

    def _direct_plan(self) -> list[tuple[str, list[int]]] | None:
        """Per group, the VMAS indices of its agents in group order; None where the direct step
        would not be VmasWrapper's (discrete actions, heterogeneous groups)."""
        plan = self.__dict__.get("_direct_plan_cache", False)
        if plan is not False:
            return plan
        env = self._env
        plan = None
        # dict observations (a Composite spec) are VmasWrapper's to nest
        tensor_obs = all(not isinstance(self.full_observation_spec[g, "observation"], Composite) for g in self.group_map)
        if env.continuous_actions and not any(self.het_specs_map.values()) and tensor_obs:
            plan = [(g, [self.agent_names_to_indices_map[a] for a in names]) for g, names in self.group_map.items()]
        self.__dict__["_direct_plan_cache"] = plan
        order = None
        if plan is not None:
            # VmasWrapper._step's action order: agent i (VMAS order) reads slot i of the concatenated groups
            flat = [i for _, idx in plan for i in idx]
            order = [flat.index(i) for i in range(len(flat))]
        self.__dict__["_direct_action_order"] = order
        self.__dict__["_direct_env_step"] = (_lean_step_fn(env) or env.step) if plan is not None else None
        return plan

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        plan = self._direct_plan()
        if plan is None:
            return super()._step(tensordict)
        actions: list[torch.Tensor] = []
        for g, _ in plan:
            actions.extend(tensordict.get((g, "action")).unbind(dim=1))
        order = self.__dict__["_direct_action_order"]
        obs, rews, dones, infos = self.__dict__["_direct_env_step"]([actions[k] for k in order])
        batch = self.batch_size
        dones = dones.unsqueeze(-1) if dones.ndim == len(batch) else dones  # VmasWrapper.read_done
        source: dict[str, Any] = {"done": dones, "terminated": dones.clone()}
        for g, idx in plan:
            agent_obs = [obs[i] for i in idx]
            if agent_obs[0].ndim == len(batch):  # VmasWrapper.read_obs on a per-env scalar
                agent_obs = [o.unsqueeze(-1) for o in agent_obs]
            reward = torch.stack([rews[i] for i in idx], dim=1)
            if reward.ndim == len(batch) + 1:  # VmasWrapper.read_reward: (*B,) -> (*B, 1) per agent
                reward = reward.unsqueeze(-1)
            group = {"observation": torch.stack(agent_obs, dim=1), "reward": reward}
            agent_infos = [self.read_info(infos[i]) for i in idx]
            if any(info is not None for info in agent_infos):
                if any(info is None for info in agent_infos):
                    raise ValueError(f"DirectVmasWrapper: group {g!r} has agents with and without infos; "
                                     f"use VmasWrapper")
                group["info"] = LazyStackedTensorDict.maybe_dense_stack(agent_infos, dim=1).to_tensordict()
            source[g] = TensorDict(group, batch_size=(*batch, len(idx)), device=self.device)
        return TensorDict(source, batch_size=batch, device=self.device)
