"""Centralised per-agent critics q_i(s, a[, b]) across ALL groups (MADDPG, M3DDPG, RMAAC).

torchrl's own multi-agent critics see one group only; an MADDPG critic of agent i must see every
group's observations and actions (and, for RMAAC, every state adversary's action b). A
:class:`CentralisedCritic` of group g flattens all its inputs into one joint vector of size D and
feeds agent i's copy of it to agent i's network: a decentralised :class:`~torchrl.modules.MultiAgentMLP`
over the group's ``n_g`` agents (batched matmuls, no Python loop), giving ``(g, "state_action_value")`` of
shape ``(*B, n_g, 1)``.

Per-agent joint inputs: an input may also come with one row per critic agent, shape
``(*B, n_g, n_h, d_h)`` instead of ``(*B, n_h, d_h)``. MADDPG's actor loss (agent i's own action from
π, the others from the buffer) and M3DDPG's minimax step (the others' actions moved against q_i) need
a different joint action for every q_i; rows are independent, so a single backward pass gives every
q_i's gradient with respect to its own row.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import EnvBase
from torchrl_mgspa.modules.actors import FusedMultiAgentMLP, GroupSpec, group_specs

__all__ = ["CentralisedCritic", "make_critics"]


class CentralisedCritic(TensorDictModuleBase):
    """Per-agent critics of one group over the joint inputs of every group.

    Args:
        group: the group whose agents' values are computed (``n_agents`` rows out).
        in_shapes: ordered mapping ``nested key -> (n_agents_h, feature_dim)`` of every input
            (every group's true observation, action and optionally perturbation). The order fixes
            the layout of the joint vector.

    Keyword Args:
        n_agents: agents in ``group``.
        share_params: one network for all agents of the group (default: one per agent, as in MADDPG).
        num_cells: hidden sizes (default 2×64).
        activation_class: hidden activation (default ReLU).
        out_key: default ``(group, "state_action_value")``.
        device: device of the parameters.
        static_keys: a leading part of ``in_shapes``' keys (make_critics: every group's state) whose
            first-layer product :meth:`static_features` computes on its own, for losses that evaluate
            the critic many times on the same states (the actor steps of one update round).

    Inputs of shape ``(*B, n_h, d_h)`` are shared by all rows; inputs of shape
    ``(*B, n_agents, n_h, d_h)`` give row i its own copy (``*B`` is the tensordict's batch size).

    Examples:
        >>> from tensordict import TensorDict
        >>> critic = CentralisedCritic(
        ...     "agent",
        ...     {("adversary", "true_observation"): (1, 8), ("agent", "true_observation"): (2, 10),
        ...      ("adversary", "action"): (1, 5), ("agent", "action"): (2, 5)},
        ...     n_agents=2,
        ... )
        >>> td = TensorDict({("adversary", "true_observation"): torch.randn(4, 1, 8),
        ...                  ("agent", "true_observation"): torch.randn(4, 2, 10),
        ...                  ("adversary", "action"): torch.rand(4, 1, 5),
        ...                  ("agent", "action"): torch.rand(4, 2, 5)}, [4])
        >>> critic(td)["agent", "state_action_value"].shape
        torch.Size([4, 2, 1])
    """

    def __init__(
        self,
        group: str,
        in_shapes: Mapping[NestedKey, tuple[int, int]],
        *,
        n_agents: int,
        share_params: bool = False,
        num_cells: Sequence[int] = (64, 64),
        activation_class: type[nn.Module] = nn.ReLU,
        out_key: NestedKey | None = None,
        device: torch.device | str | None = None,
        static_keys: Sequence[NestedKey] = (),
    ) -> None:
        if not in_shapes:
            raise ValueError("in_shapes must name at least one input")
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise ValueError(f"n_agents must be a positive integer, got {n_agents!r}")
        num_cells = list(num_cells)
        if not num_cells or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in num_cells):
            raise ValueError(f"num_cells must be a non-empty sequence of positive integers, got {num_cells!r}")
        self.in_keys = list(in_shapes)
        self.out_keys = [out_key if out_key is not None else (group, "state_action_value")]
        super().__init__()
        self.group = group
        self.n_agents = n_agents
        self.in_shapes = {k: (int(n), int(d)) for k, (n, d) in in_shapes.items()}
        self.joint_dim = sum(n * d for n, d in self.in_shapes.values())
        static_keys = list(static_keys)
        if static_keys != self.in_keys[: len(static_keys)]:
            raise ValueError(f"static_keys must be a leading part of the inputs {self.in_keys}, got {static_keys}")
        self.static_keys = static_keys
        self.static_dim = sum(n * d for k, (n, d) in self.in_shapes.items() if k in static_keys)
        self.net = FusedMultiAgentMLP(
            n_agent_inputs=self.joint_dim,
            n_agent_outputs=1,
            n_agents=n_agents,
            # Decentralised over the rows: row i (agent i's joint vector) must only reach q_i, which
            # the losses rely on to get all per-agent input gradients from one backward pass.
            centralized=False,
            share_params=share_params,
            depth=len(num_cells),
            num_cells=num_cells,
            activation_class=activation_class,
            device=device,
        )
        if not self.net.fused:
            raise ValueError(f"activation_class must be an elementwise torch.nn activation without parameters "
                             f"(ReLU, Tanh, ELU, ...), got {activation_class!r}")

    def joint_input(self, tensordict: TensorDictBase, keys: Sequence[NestedKey] | None = None) -> torch.Tensor:
        """The ``(*B, n_agents, D)`` input of the per-agent networks (``keys``: only these inputs'
        columns, in layout order).

        When every input is shared by all rows (the critic loss) the result is a stride-0 ``expand``
        of one ``(*B, D)`` vector, which a shared-parameter :class:`FusedMultiAgentMLP` evaluates once.
        """
        row, parts, width = self._joint_row(tensordict, keys)
        batch = tuple(tensordict.batch_size)
        if row is not None:
            return row.expand(*batch, self.n_agents, width)
        return torch.cat([x.expand(*batch, self.n_agents, x.shape[-1]) for x in parts], dim=-1)

    def _joint_row(self, tensordict: TensorDictBase, keys: Sequence[NestedKey] | None = None):
        """``(row, parts, width)``: ``row`` the ``(*B, 1, D)`` joint vector when every input is shared
        by all rows (else None, and ``parts`` the inputs, some with one row per agent)."""
        nb = tensordict.batch_dims
        batch = tuple(tensordict.batch_size)
        parts = []
        per_row = False
        shapes = self.in_shapes if keys is None else {k: self.in_shapes[k] for k in keys}
        width = sum(n * d for n, d in shapes.values())
        for key, (n_h, d_h) in shapes.items():
            x = tensordict.get(key)
            if x.ndim == nb + 2 and tuple(x.shape[nb:]) == (n_h, d_h):
                x = x.reshape(*batch, 1, n_h * d_h)
            elif x.ndim == nb + 3 and tuple(x.shape[nb:]) == (self.n_agents, n_h, d_h):
                x = x.reshape(*batch, self.n_agents, n_h * d_h)
                per_row = True
            else:
                raise ValueError(
                    f"critic of group {self.group!r}: input {key} has shape {tuple(x.shape)}; expected "
                    f"{batch + (n_h, d_h)} or, one row per critic agent, {batch + (self.n_agents, n_h, d_h)}"
                )
            parts.append(x)
        if per_row:
            return None, parts, width
        return torch.cat(parts, dim=-1), parts, width

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.net(self.joint_input(tensordict)))
        return tensordict

    def _set_output(self, tensordict: TensorDictBase, pre: torch.Tensor) -> TensorDictBase:
        """Writes the value from the first layer's agent-major pre-activation ``pre``."""
        out = self.net.from_first_layer(pre)
        tensordict.set(self.out_keys[0], self.net.batch_major(out, tensordict.batch_size))
        return tensordict

    # ------------------------------------------------------------ first-layer products kept over a round
    # The first layer is linear, so its product with the joint vector is the sum of its products with
    # the vector's column blocks. During the actor (and state-adversary) steps of an update round the
    # critic is fixed and some blocks are the minibatch's in every step; the losses multiply those
    # once per round (MultiGroupLoss.frozen_critic) and only the changing blocks per step.
    def column_offset(self, key: NestedKey) -> int:
        """First column of ``key``'s block in the joint vector."""
        offset = 0
        for k, (n, d) in self.in_shapes.items():
            if k == key:
                return offset
            offset += n * d
        raise KeyError(f"{key} is not an input of the critic of group {self.group!r}")

    def joint_features(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The first layer's product with the joint vector of ``tensordict`` (every input shared by
        all rows), with the bias, agent-major ``(n_agents or 1, prod(B), hidden)``."""
        return self.net.first_layer(self.joint_input(tensordict))

    def forward_with_own_slots(self, tensordict: TensorDictBase, joint: torch.Tensor,
                               changes: Mapping[NestedKey, torch.Tensor]) -> TensorDictBase:
        """:meth:`forward` where row i's own slot of each ``changes`` block is moved by
        ``changes[key][..., i, :]`` from what ``tensordict`` holds there.

        ``joint`` is :meth:`joint_features` of ``tensordict``. The MADDPG and RMAAC actor losses
        give row i the buffer's joint vector with agent i's own action (and perturbation) replaced:
        the first layer is linear, so that is ``joint`` plus a ``d``-column product per agent of the
        change in its own slot. ``changes`` keys must be blocks of this critic's own group.
        """
        pre = joint
        for key, change in changes.items():
            pre = pre + self.net.own_slot_products(change, self.column_offset(key))
        return self._set_output(tensordict, pre)

    def static_features(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The first layer's product with the ``static_keys`` inputs (with the bias), agent-major."""
        return self.net.first_layer(self.joint_input(tensordict, self.static_keys), 0, self.static_dim)

    def forward_with_static(self, tensordict: TensorDictBase, static: torch.Tensor) -> TensorDictBase:
        """:meth:`forward` given :meth:`static_features` of the same static inputs (same values)."""
        dynamic = self.in_keys[len(self.static_keys):]
        dyn = self.net.first_layer(self.joint_input(tensordict, dynamic), self.static_dim, self.joint_dim, bias=False)
        return self._set_output(tensordict, static + dyn)


def make_critics(
    env_or_specs: EnvBase | Mapping[str, GroupSpec],
    *,
    with_perturbation: bool = False,
    state_key: str = "true_observation",
    action_key: str = "action",
    perturbation_key: str = "perturbation",
    share_params: bool = False,
    num_cells: Sequence[int] = (64, 64),
    activation_class: type[nn.Module] = nn.ReLU,
    device: torch.device | str | None = None,
) -> dict[str, CentralisedCritic]:
    """One :class:`CentralisedCritic` per group, each reading every group's state and action.

    Joint vector layout (same for every critic): every group's ``state_key`` in group order, then
    every group's ``action_key``, then (``with_perturbation``) every group's ``perturbation_key``.

    Args:
        env_or_specs: see :func:`~torchrl_mgspa.modules.actors.group_specs`.

    Keyword Args:
        with_perturbation: add the state adversaries' actions b (RMAAC's q_i(s, a, b)).
        state_key: leaf name of the state the critics read. ``"true_observation"`` (default) is the
            clean s written by ``StatePerturbation``; use ``"observation"`` on an env without it.
        action_key / perturbation_key: leaf names of a and b.
        share_params: one network for all agents of a group.
        num_cells / activation_class: hidden layers (default 2×64 ReLU).
        device: device of the parameters.

    Returns:
        ``dict[group, CentralisedCritic]`` in group order.

    Examples:
        >>> from torchrl.data import Bounded
        >>> specs = {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
        ...          "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}
        >>> critics = make_critics(specs, with_perturbation=True)
        >>> critics["agent"].joint_dim  # 8 + 20 + 5 + 10 + 8 + 20
        71
    """
    # Observation sizes come from the "observation" spec: the true observation has the same shape.
    specs = group_specs(env_or_specs, action_key=action_key)
    in_shapes: dict[NestedKey, tuple[int, int]] = {}
    for g, s in specs.items():
        in_shapes[(g, state_key)] = (s.n_agents, s.obs_dim)
    for g, s in specs.items():
        in_shapes[(g, action_key)] = (s.n_agents, s.action_dim)
    if with_perturbation:
        for g, s in specs.items():
            in_shapes[(g, perturbation_key)] = (s.n_agents, s.obs_dim)
    return {
        g: CentralisedCritic(
            g,
            in_shapes,
            n_agents=s.n_agents,
            share_params=share_params,
            num_cells=num_cells,
            activation_class=activation_class,
            device=device,
            static_keys=[(h, state_key) for h in specs],
        )
        for g, s in specs.items()
    }
