"""``DirectVmasWrapper``: torchrl's :class:`~torchrl.envs.libs.vmas.VmasWrapper` with a leaner ``_step``.

VmasWrapper's step builds one TensorDict per agent, stacks them lazily, densifies the stack and
wraps it in another TensorDict, and reads ``continuous_actions`` / ``n_agents`` through
``EnvBase.__getattr__``, which lists ``dir()`` of the module on every look-up. On VMAS CN with 60
envs that is about a third of a step (``python benchmarks/micro_costs.py vmas``: raw VMAS step
≈ 1.5 ms, VmasWrapper.step ≈ 2.2 ms), and W1's collector makes 2000 of them. This subclass steps
the same VMAS env with the same actions and writes the same entries (each group's observations and
rewards stacked along the agent dimension in one ``torch.stack``, the root ``done`` and a cloned
``terminated``, the agents' infos as VmasWrapper stacks them), all of it looked up once at
construction. Specs, resets, seeding and everything else are VmasWrapper's own.

Used only where it is provably the same computation (:meth:`DirectVmasWrapper._direct_plan`):
continuous actions, homogeneous groups, tensor (not dict) observation specs; otherwise every step
is VmasWrapper's. tests/test_vmas_direct.py compares it with VmasWrapper entry by entry, resets included.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from torchrl.data import Composite
from torchrl.envs.libs.vmas import VmasWrapper

__all__ = ["DirectVmasWrapper"]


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
        return plan

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        plan = self._direct_plan()
        if plan is None:
            return super()._step(tensordict)
        actions: list[torch.Tensor] = []
        for g, _ in plan:
            actions.extend(tensordict.get((g, "action")).unbind(dim=1))
        order = self.__dict__["_direct_action_order"]
        obs, rews, dones, infos = self._env.step([actions[k] for k in order])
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
