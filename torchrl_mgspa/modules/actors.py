"""Deterministic agent actors π^i(s̃^i), one tensordict module per group, and the collector policy.

Each group's actor is a torchrl :class:`~torchrl.modules.MultiAgentMLP` (decentralised: agent i reads
only its own ``(group, "observation")``, which is the PERTURBED s̃ when a ``StatePerturbation``
transform is appended) followed by torchrl's :class:`~torchrl.modules.TanhModule`, which maps the
network output into the action spec's box (mpe2: [0, 1]^5, VMAS: [-1, 1]^d).

Exploration is separate (torchrl's :class:`~torchrl.modules.AdditiveGaussianModule`, active only in
``ExplorationType.RANDOM``): the loss modules use the bare actors, the collector uses
:func:`make_collector_policy`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP, TanhModule

__all__ = [
    "FusedMultiAgentMLP",
    "affine",
    "GroupSpec",
    "group_specs",
    "make_actors",
    "make_collector_policy",
    "make_exploration",
]


#: the activations the batched layers apply as they are (elementwise, without parameters)
_ELEMENTWISE = (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.Sigmoid, nn.GELU, nn.SiLU, nn.Softplus, nn.Mish,
                nn.SELU, nn.CELU, nn.ReLU6, nn.Hardtanh, nn.Hardswish, nn.Hardsigmoid, nn.Softsign, nn.Tanhshrink)


def affine(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """One Linear layer on the agent-major ``h`` ``(n, B, in)``: ``weight`` ``(n, out, in)`` per agent
    (a batched matmul) or ``(out, in)`` shared by every agent; ``bias`` ``(n, out)``, ``(out,)`` or None."""
    if weight.ndim == 2:
        return torch.nn.functional.linear(h, weight, bias)
    if bias is None:
        return torch.bmm(h, weight.transpose(-1, -2))
    return torch.baddbmm(bias.unsqueeze(-2), h, weight.transpose(-1, -2))


class FusedMultiAgentMLP(MultiAgentMLP):
    """A :class:`~torchrl.modules.MultiAgentMLP` whose decentralised forward is one batched matmul per
    layer instead of ``torch.vmap`` over a functional call.

    Same parameters, same layout (``params`` stacked ``(n_agents, out, in)``, or ``(out, in)`` when
    shared), same state dict and same maths as its parent, so checkpoints and functional parameter
    swaps (``to_module``) work unchanged. vmap re-enters the functional machinery on every call,
    which for networks as small as the paper's costs more than the arithmetic.

    The layers run AGENT-MAJOR: a hidden activation is ``(n_agents, prod(B), hidden)``, the layout of
    ``baddbmm`` over the agent dimension (:meth:`first_layer`, :meth:`from_first_layer`; the
    centralised critics and :mod:`~torchrl_mgspa.modules.mlp_grad` build on them). With shared
    parameters, an input whose rows are identical (a stride-0 ``expand`` along the agent dimension,
    as a centralised critic's joint vector) is evaluated as one row and the output expanded to every
    agent; its backward then sums the agents' gradients, as n identical rows would.

    A centralised network (or one with layers other than Linear and the elementwise activations of
    ``_ELEMENTWISE``) runs its parent's forward.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        plan: list[tuple[str, Any]] = []
        for name, child in self._empty_net.named_children():
            if isinstance(child, nn.Linear):
                plan.append(("linear", name))
            elif type(child) in _ELEMENTWISE:
                plan.append(("act", child))  # stateless and elementwise: any layout will do
            else:
                plan = []
                break
        fused = bool(plan) and plan[0][0] == "linear" and not self.centralized and self.agent_dim == -2
        self._plan = plan if fused else None

    @property
    def fused(self) -> bool:
        """Whether the batched-matmul layers (:meth:`first_layer`, :meth:`from_first_layer`) are used."""
        return self._plan is not None

    @property
    def layer_plan(self) -> list[tuple[str, Any]]:
        """``("linear", name)`` and ``("act", module)`` entries in order (empty when not :attr:`fused`)."""
        return list(self._plan or [])

    def _linear(self, h: torch.Tensor, name: str, *, bias: bool = True, columns: slice | None = None) -> torch.Tensor:
        """Layer ``name`` on the agent-major ``h`` (``columns``: those input columns of its weight only)."""
        w = self.params.get((name, "weight"))
        if columns is not None:
            w = w[..., columns]
        return affine(h, w, self.params.get((name, "bias")) if bias else None)

    def agent_major(self, x: torch.Tensor) -> torch.Tensor:
        """``(*B, n_agents, d)`` -> ``(n_agents, prod(B), d)``; with shared parameters, identical rows
        (stride 0 along the agent dimension) give ``(1, prod(B), d)``."""
        rows = x.reshape(-1, self.n_agents, x.shape[-1])
        if self.share_params and x.stride(-2) == 0:
            rows = rows[:, :1]
        return rows.transpose(0, 1)

    def batch_major(self, h: torch.Tensor, batch: Sequence[int]) -> torch.Tensor:
        """The inverse of :meth:`agent_major`: ``(n or 1, prod(B), d)`` -> ``(*B, n_agents, d)``."""
        out = h.transpose(0, 1).reshape(*batch, h.shape[0], h.shape[-1])
        return out.expand(*batch, self.n_agents, h.shape[-1])

    def first_layer(self, x: torch.Tensor, start: int = 0, stop: int | None = None, *, bias: bool = True) -> torch.Tensor:
        """The first layer's product with input columns ``start:stop`` only, agent-major: ``x`` is
        ``(*B, n_agents, stop - start)``, the result ``(n_agents, prod(B), hidden)`` (``(1, ...)`` for
        identical rows with shared parameters), the bias added if ``bias``.

        The first layer is linear, so the pre-activation of a joint vector ``[x_A, x_B]`` is the sum of
        its column blocks' products: a block that stays fixed over many calls (a centralised critic's
        state part during the actor steps of a round) can be multiplied once.
        """
        stop = self.n_agent_inputs if stop is None else stop
        return self._linear(self.agent_major(x), self._plan[0][1], bias=bias, columns=slice(start, stop))

    def own_slot_products(self, x: torch.Tensor, start: int) -> torch.Tensor:
        """Row i times the first-layer columns of ITS OWN slot of a per-agent block, agent-major.

        The block starts at input column ``start`` and holds ``n_agents`` slots of ``d = x.shape[-1]``
        columns; row i (agent i) is multiplied by slot i's columns only, no bias. ``x``: ``(*B, n, d)``,
        result ``(n, prod(B), hidden)``: the part of the pre-activation that agent i's own entry makes.
        """
        n, d = self.n_agents, x.shape[-1]
        weight = self.params.get((self._plan[0][1], "weight"))
        block = weight[..., start:start + n * d].unflatten(-1, (n, d))
        if self.share_params:
            per_row = block.permute(1, 0, 2)  # (n, H, d): the same weight, slot i for row i
        else:
            per_row = torch.diagonal(block, dim1=0, dim2=2).permute(2, 0, 1)  # (n, H, d): W_i's slot i
        return torch.bmm(x.reshape(-1, n, d).transpose(0, 1), per_row.transpose(-1, -2))

    def from_first_layer(self, pre: torch.Tensor) -> torch.Tensor:
        """The rest of the network from the first layer's (agent-major) pre-activation ``pre``."""
        return self._after_first_layer(pre, None)

    def _after_first_layer(self, pre: torch.Tensor, activations: list | None) -> torch.Tensor:
        h = pre
        for kind, item in self._plan[1:]:
            h = item(h) if kind == "act" else self._linear(h, item)
            if kind == "act" and activations is not None:
                activations.append(h.detach())
        return h

    def _fused_input(self, inputs: tuple) -> torch.Tensor | None:
        x = inputs[0] if len(inputs) == 1 else None
        if self._plan is None or x is None or x.ndim < 2 or x.shape[-2] != self.n_agents:
            return None
        return x

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = self._fused_input(inputs)
        if x is None:
            return super().forward(*inputs)
        return self.batch_major(self.from_first_layer(self.first_layer(x)), x.shape[:-2])

    def forward_with_activations(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """:meth:`forward` on the one input ``x`` ``(*B, n_agents, d)``, and its hidden activations'
        outputs, agent-major and detached (None when the fused layers do not apply): what
        :func:`~torchrl_mgspa.modules.mlp_grad.input_vjp` would otherwise compute again."""
        if self._fused_input((x,)) is None:
            return self(x), None
        activations: list[torch.Tensor] = []
        out = self._after_first_layer(self.first_layer(x), activations)
        return self.batch_major(out, x.shape[:-2]), activations


@dataclass(frozen=True)
class GroupSpec:
    """What the module factories need to know about one group of agents.

    Attributes:
        n_agents: number of agents in the group.
        obs_dim: size of one agent's observation.
        action_spec: the group's action spec, a :class:`~torchrl.data.Bounded` of shape
            ``(n_agents, action_dim)``.
    """

    n_agents: int
    obs_dim: int
    action_spec: Bounded

    @property
    def action_dim(self) -> int:
        return int(self.action_spec.shape[-1])


def _check_group_spec(group: str, spec: GroupSpec) -> None:
    if not isinstance(spec, GroupSpec):
        raise ValueError(f"group {group!r}: expected a GroupSpec, got {type(spec).__name__}")
    if not isinstance(spec.action_spec, Bounded):
        raise ValueError(
            f"group {group!r}: deterministic actors need a Bounded (continuous box) action spec, "
            f"got {type(spec.action_spec).__name__}; use continuous actions"
        )
    if tuple(spec.action_spec.shape[:-1]) != (spec.n_agents,):
        raise ValueError(
            f"group {group!r}: action spec shape {tuple(spec.action_spec.shape)} does not start with "
            f"n_agents={spec.n_agents}"
        )


def group_specs(
    env_or_specs: EnvBase | Mapping[str, GroupSpec],
    *,
    obs_key: str = "observation",
    action_key: str = "action",
) -> dict[str, GroupSpec]:
    """Per-group sizes and action specs, read from a multi-agent torchrl env or given directly.

    Args:
        env_or_specs: a torchrl env with a ``group_map`` (PettingZooWrapper, VmasEnv, or either
            wrapped in transforms), or a mapping ``group -> GroupSpec`` (returned checked, as a dict).

    Keyword Args:
        obs_key: leaf name of the observation read per group (default ``"observation"``).
        action_key: leaf name of the action per group (default ``"action"``).

    Returns:
        ``dict[group, GroupSpec]`` in the env's group order (the order joint vectors use).

    Raises:
        ValueError: on an env without groups, or a group without a bounded action / observation.

    Examples:
        >>> from torchrl.data import Bounded
        >>> specs = group_specs({"agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))})
        >>> specs["agent"].action_dim
        5
    """
    if isinstance(env_or_specs, Mapping):
        out = dict(env_or_specs)
        if not out:
            raise ValueError("env_or_specs must name at least one group")
        for g, spec in out.items():
            _check_group_spec(g, spec)
        return out
    group_map = _group_map(env_or_specs, action_key)
    if not group_map:
        raise ValueError(
            "env_or_specs must be a multi-agent torchrl env with a group_map (PettingZooWrapper, VmasEnv) "
            f"or a mapping group -> GroupSpec, got {type(env_or_specs).__name__}"
        )
    action_spec = env_or_specs.full_action_spec_unbatched
    obs_spec = env_or_specs.full_observation_spec_unbatched
    out = {}
    for g, agents in group_map.items():
        if (g, action_key) not in action_spec.keys(True, True):
            raise ValueError(f"group {g!r} has no ({g!r}, {action_key!r}) action in the env's action spec")
        if (g, obs_key) not in obs_spec.keys(True, True):
            raise ValueError(f"group {g!r} has no ({g!r}, {obs_key!r}) observation in the env's observation spec")
        obs = obs_spec[g, obs_key]
        if len(obs.shape) != 2:
            raise ValueError(f"group {g!r}: observation must be (n_agents, obs_dim), got shape {tuple(obs.shape)}")
        spec = GroupSpec(n_agents=len(agents), obs_dim=int(obs.shape[-1]), action_spec=action_spec[g, action_key])
        _check_group_spec(g, spec)
        out[g] = spec
    return out


def _group_map(env: Any, action_key: str) -> dict[str, list[str]] | None:
    """The env's group map; for a batched env (mpe2's SerialEnv), read from the action spec.

    A SerialEnv forwards unknown attributes to its sub-envs, which do not exist before it starts:
    ``group_map`` then recurses without end. Its specs are known without starting it, and the
    groups' sizes are all the factories need.
    """
    from torchrl.envs import TransformedEnv
    from torchrl.envs.batched_envs import BatchedEnvBase

    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    if not isinstance(base, BatchedEnvBase):
        return getattr(env, "group_map", None)
    spec = env.full_action_spec_unbatched
    out = {}
    for g in spec.keys():
        sub = spec[g]
        if isinstance(sub, Composite) and action_key in sub.keys():
            out[g] = [f"{g}_{i}" for i in range(sub[action_key].shape[0])]
    return out or None


def make_actors(
    env_or_specs: EnvBase | Mapping[str, GroupSpec],
    *,
    share_params: bool = False,
    num_cells: Sequence[int] = (64, 64),
    activation_class: type[nn.Module] = nn.ReLU,
    obs_key: str = "observation",
    action_key: str = "action",
    device: torch.device | str | None = None,
) -> dict[str, TensorDictSequential]:
    """One deterministic actor per group: ``(g, obs_key)`` → MultiAgentMLP → tanh into the box → ``(g, action_key)``.

    Args:
        env_or_specs: see :func:`group_specs`.

    Keyword Args:
        share_params: one network for all agents of a group (default: one per agent, as in MADDPG).
        num_cells: hidden layer sizes (default 2×64, the paper's Table tab_para).
        activation_class: hidden activation (default ReLU, the paper's).
        obs_key: leaf name of the observation the actor reads.
        action_key: leaf name of the action it writes (the pre-squash output goes to
            ``(g, action_key + "_param")``).
        device: device of the parameters.

    Returns:
        ``dict[group, TensorDictSequential]`` in group order.

    Examples:
        >>> from torchrl.data import Bounded
        >>> from tensordict import TensorDict
        >>> actors = make_actors({"agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))})
        >>> td = actors["agent"](TensorDict({("agent", "observation"): torch.randn(4, 2, 10)}, [4]))
        >>> a = td["agent", "action"]
        >>> a.shape, bool(((a >= 0) & (a <= 1)).all())
        (torch.Size([4, 2, 5]), True)
    """
    specs = group_specs(env_or_specs, obs_key=obs_key, action_key=action_key)
    num_cells = list(num_cells)
    if not num_cells or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in num_cells):
        raise ValueError(f"num_cells must be a non-empty sequence of positive integers, got {num_cells!r}")
    actors = {}
    for g, spec in specs.items():
        net = FusedMultiAgentMLP(
            n_agent_inputs=spec.obs_dim,
            n_agent_outputs=spec.action_dim,
            n_agents=spec.n_agents,
            centralized=False,
            share_params=share_params,
            depth=len(num_cells),
            num_cells=num_cells,
            activation_class=activation_class,
            device=device,
        )
        param_key = (g, action_key + "_param")
        actors[g] = TensorDictSequential(
            TensorDictModule(net, in_keys=[(g, obs_key)], out_keys=[param_key]),
            TanhModule(in_keys=[param_key], out_keys=[(g, action_key)], spec=spec.action_spec.to(device or "cpu")),
        )
    return actors


def make_exploration(
    env_or_specs: EnvBase | Mapping[str, GroupSpec],
    *,
    sigma_init: float = 0.1,
    sigma_end: float | None = None,
    annealing_num_steps: int = 1,
    action_key: str = "action",
    device: torch.device | str | None = None,
) -> dict[str, AdditiveGaussianModule]:
    """Additive Gaussian exploration per group, projected back into the action box.

    torchrl adds ``sigma · N(0, 1)`` to the action (an absolute scale, not relative to the box), so for
    mpe2's [0, 1] box ``sigma_init=0.1`` is 10 % of the range. Call ``module.step(frames)`` to anneal
    towards ``sigma_end`` (constant by default).

    Args:
        env_or_specs: see :func:`group_specs`.

    Keyword Args:
        sigma_init: initial noise scale.
        sigma_end: final noise scale (default: ``sigma_init``, no annealing).
        annealing_num_steps: steps from ``sigma_init`` to ``sigma_end``.
        action_key: leaf name of the action.
        device: device of the buffers.

    Returns:
        ``dict[group, AdditiveGaussianModule]``.
    """
    specs = group_specs(env_or_specs, action_key=action_key)
    sigma_end = sigma_init if sigma_end is None else sigma_end
    for name, v in (("sigma_init", sigma_init), ("sigma_end", sigma_end)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0:
            raise ValueError(f"{name} must be a number >= 0, got {v!r}")
    if sigma_end > sigma_init:
        raise ValueError(f"sigma_end ({sigma_end}) must be <= sigma_init ({sigma_init})")
    if isinstance(annealing_num_steps, bool) or not isinstance(annealing_num_steps, int) or annealing_num_steps < 1:
        raise ValueError(f"annealing_num_steps must be a positive integer, got {annealing_num_steps!r}")
    out = {}
    for g, spec in specs.items():
        full = Composite({g: Composite({action_key: spec.action_spec}, shape=(spec.n_agents,))})
        out[g] = AdditiveGaussianModule(
            spec=full,
            sigma_init=float(sigma_init),
            sigma_end=float(sigma_end),
            annealing_num_steps=annealing_num_steps,
            action_key=(g, action_key),
            device=device,
        )
    return out


class _DirectCollectorPolicy(TensorDictModuleBase):
    """The collector policy of :func:`make_actors` / :func:`make_exploration` modules, called directly.

    Computes what ``TensorDictSequential(actor_g, exploration_g, ...)`` computes, group by group in
    the same order, with the same module objects (shared parameters, the exploration module's live
    ``sigma``): the actor's network, then :class:`~torchrl.modules.TanhModule`'s map into the box
    (its own buffers, its formula), then the exploration module's noise as its ``_add_noise`` draws
    it (:func:`_additive_gaussian_noise`: the same ``torch.normal`` call, the projection as a clamp). What it skips is the per-call tensordict-module
    machinery (``dispatch``, skip-existing, ``TensorDict.from_any`` on every output, which looks
    for pandas on the import path each time): on CN's 2x64 actors that is about 3/4 of a policy call,
    and the collector makes one per env step. Built by :func:`make_collector_policy` only for the
    exact module layout it checks (:func:`_direct_layout`); tests/test_collector_policy.py checks it
    entry by entry against the sequential policy.
    """

    def __init__(self, groups: list[tuple[str, TensorDictSequential, Any]]) -> None:
        super().__init__()
        self.actors = nn.ModuleList([actor for _, actor, _ in groups])
        self.exploration = nn.ModuleList([explore for _, _, explore in groups if explore is not None])
        plan = []
        for _, actor, explore in groups:
            net_module, tanh = actor[0], actor[1]
            plan.append((net_module.in_keys[0], net_module.out_keys[0], tanh.out_keys[0], net_module.module, tanh,
                         *_tanh_bound_names(tanh), explore))
        self._plan = plan
        self.in_keys = [p[0] for p in plan]
        self.out_keys = [k for p in plan for k in (p[1], p[2])]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mode = exploration_type()
        noisy = mode is ExplorationType.RANDOM or mode is None  # AdditiveGaussianModule.forward's test
        for in_key, param_key, action_key, net, tanh, low_name, high_name, explore in self._plan:
            param = net(tensordict.get(in_key))
            tensordict.set(param_key, param)
            feature = _tanh_into_box(tanh, param, low_name, high_name)
            if explore is not None and noisy:
                feature = _additive_gaussian_noise(explore, feature)
            tensordict.set(action_key, feature)
        return tensordict


def _tanh_bound_names(tanh: TanhModule) -> tuple[str, str]:
    """The names of the buffers in which TanhModule keeps its one out key's box bounds."""
    out_key = tanh.out_keys[0]
    name = out_key if isinstance(out_key, str) else "_".join(out_key)
    return f"{name}_low", f"{name}_high"


def _tanh_into_box(tanh: TanhModule, param: torch.Tensor, low_name: str, high_name: str) -> torch.Tensor:
    """:class:`~torchrl.modules.TanhModule`'s forward for its one key (``clamp=False``, as
    :func:`_direct_layout` checks): tanh, then the affine map into ``[low, high]`` from its own buffers."""
    feature = param.tanh()
    if tanh.non_trivial:
        low, high = getattr(tanh, low_name), getattr(tanh, high_name)
        feature = low + (high - low) * (feature + 1) / 2
    return feature


def direct_actor_call(actor: Any, x: torch.Tensor, *,
                      activations: list | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(action, pre-squash output)`` of a :func:`make_actors` actor on its one input ``x``, computed
    as the module would (its network, then TanhModule's map) without the tensordict-module
    machinery; only for actors where :func:`direct_actor_keys` is not None. A list passed as
    ``activations`` receives the network's hidden activations
    (:meth:`FusedMultiAgentMLP.forward_with_activations`; nothing where those do not apply)."""
    net_module, tanh = actor[0], actor[1]
    if activations is None:
        param = net_module.module(x)
    else:
        param, kept = net_module.module.forward_with_activations(x)
        activations.extend(kept or [])
    return _tanh_into_box(tanh, param, *_tanh_bound_names(tanh)), param


def direct_actor_keys(actor: Any) -> tuple[Any, Any, Any] | None:
    """``(input key, pre-squash output key, action key)`` if ``actor`` has make_actors' exact layout
    (see :func:`_direct_layout`), so that :func:`direct_actor_call` computes what it computes; else None."""
    if not _direct_layout(actor, None):
        return None
    return actor[0].in_keys[0], actor[0].out_keys[0], actor[1].out_keys[0]


def _additive_gaussian_noise(module: AdditiveGaussianModule, action: torch.Tensor) -> torch.Tensor:
    """``AdditiveGaussianModule._add_noise`` with its projection written as the clamp it amounts to.

    The same ``torch.normal`` call on the module's live ``mean`` / ``std`` / ``sigma`` buffers, so the
    same draws. ``spec.project`` is ``val if spec.is_in(val) else clamp(val, low, high)``, and the
    clamp leaves an in-box value unchanged, so the clamp alone gives the same tensor values; the
    ``is_in`` test it saves (shape broadcasting, two reductions, a sync) costs more than the clamp.
    """
    spec = module.spec[module.action_key]
    mean = module.mean.expand(action.shape)
    std = module.std.expand(action.shape)
    if not mean.dtype.is_floating_point:
        mean = mean.to(torch.get_default_dtype())
    if not std.dtype.is_floating_point:
        std = std.to(torch.get_default_dtype())
    noise = torch.normal(mean=mean, std=std)
    if noise.device != action.device:
        noise = noise.to(action.device)
    action = action + noise * module.sigma
    low, high = spec._get_space_bounds(action.device)
    return torch.clamp(action, low.expand_as(action), high.expand_as(action))


def _no_hooks(module: nn.Module) -> bool:
    return not (module._forward_hooks or module._forward_pre_hooks)


def _direct_layout(actor: Any, explore: Any) -> bool:
    """Whether ``actor`` is make_actors' ``TensorDictSequential(TensorDictModule(net), TanhModule)`` and
    ``explore`` (or ``None``) make_exploration's AdditiveGaussianModule on its action, all unhooked."""
    if type(actor) is not TensorDictSequential or len(actor.module) != 2 or not _no_hooks(actor):
        return False
    net_module, tanh = actor[0], actor[1]
    if (type(net_module) is not TensorDictModule or type(tanh) is not TanhModule or not _no_hooks(net_module)
            or not _no_hooks(tanh) or not _no_hooks(net_module.module)):
        return False
    if (len(net_module.in_keys) != 1 or len(net_module.out_keys) != 1 or net_module.method is not None
            or net_module.method_kwargs or net_module._kwargs is not None or net_module.inplace is not True
            or actor._select_before_return or actor.inplace not in (None, True)):
        return False
    if list(tanh.in_keys) != list(net_module.out_keys) or len(tanh.out_keys) != 1 or tanh.clamp:
        return False
    if explore is None:
        return True
    return (type(explore) is AdditiveGaussianModule and _no_hooks(explore) and not explore.safe
            and explore.action_key == tanh.out_keys[0] and explore.spec is not None
            and isinstance(explore.spec[explore.action_key], Bounded))


def make_collector_policy(
    actors: Mapping[str, TensorDictModule],
    exploration: Mapping[str, Any] | None = None,
) -> TensorDictModuleBase:
    """The policy a collector runs: every group's actor, then that group's exploration module.

    Under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the exploration modules are
    no-ops, so the same object serves for evaluation. For the modules :func:`make_actors` and
    :func:`make_exploration` build, the result computes the same entries as a
    :class:`~tensordict.nn.TensorDictSequential` of them, with the same random draws, without the
    per-call tensordict-module overhead (see ``_DirectCollectorPolicy``); for any other modules it is
    that TensorDictSequential.

    Args:
        actors: ``dict[group, actor]`` from :func:`make_actors` (their parameters are shared, not copied:
            optimiser steps on the loss's actor parameters reach this policy).
        exploration: ``dict[group, module]`` from :func:`make_exploration`, or ``None`` for a purely
            deterministic policy.

    Returns:
        a tensordict module over all groups, reading ``(g, obs_key)`` and writing ``(g, "action")``
        (and the pre-squash ``(g, "action_param")``).
    """
    if not actors:
        raise ValueError("actors must contain at least one group")
    exploration = {} if exploration is None else exploration
    unknown = set(exploration) - set(actors)
    if unknown:
        raise ValueError(f"exploration has groups {sorted(unknown)} that have no actor; actors: {sorted(actors)}")
    groups = [(g, actors[g], exploration.get(g)) for g in actors]
    if all(_direct_layout(actor, explore) for _, actor, explore in groups):
        return _DirectCollectorPolicy(groups)
    return TensorDictSequential(*[m for _, actor, explore in groups for m in (actor, explore) if m is not None])
