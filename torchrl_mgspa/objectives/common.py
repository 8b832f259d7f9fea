"""Machinery shared by the three losses: many groups, centralised critics, per-agent joint inputs.

torchrl's DDPGLoss handles one group whose critic sees only that group (REFERENCE.md §5). Here the
critic of every agent of every group reads all groups' states and actions, so the losses hold
``nn.ModuleDict``s of per-group modules, made functional with ``convert_to_functional`` so that
:class:`~torchrl.objectives.SoftUpdate` finds ``target_actor_network_params`` and
``target_value_network_params`` (and RMAAC's ``target_adversary_network_params``).
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _cache_values, distance_loss
from torchrl.objectives.value import TD0Estimator

from torchrl_mgspa.modules.actors import direct_actor_call, direct_actor_keys

__all__ = ["MultiGroupLoss", "OwnSlot"]

LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
#: γ of the paper's Table tab_para; torchrl's generic TD(0) default (0.99) is not the paper's.
DEFAULT_GAMMA = 0.95


def _is_value_type(value_type, member: ValueEstimators) -> bool:
    return value_type is member or (isinstance(value_type, str) and value_type.upper() == member.name)


def replace_own(rows: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
    """Row i, slot i of ``rows`` ``(*B, n, n, d)`` := ``own[..., i, :]`` (``own``: ``(*B, n, d)``).

    Gives each agent i a joint action where only its own entry is replaced (MADDPG's actor update:
    a_i = π_i(o_i), the others from the buffer). Gradients flow into ``own`` at the diagonal only.
    """
    n = own.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=own.device).unsqueeze(-1)
    return torch.where(eye, own.unsqueeze(-3), rows)


@dataclass(frozen=True)
class OwnSlot:
    """A per-row critic input given lazily: row i is ``base`` with agent i's entry replaced by
    ``own[..., i, :]`` (``replace_own(as_rows(base, n), own)``, which :meth:`rows` builds).

    The MADDPG and RMAAC actor losses pass their own group's action (and perturbation) this way, so
    that a critic supporting it (:meth:`CentralisedCritic.forward_with_own_slots
    <torchrl_mgspa.modules.critics.CentralisedCritic.forward_with_own_slots>`) multiplies only the
    own entries per row; any other critic gets the materialised rows.
    """

    base: torch.Tensor
    own: torch.Tensor

    def rows(self) -> torch.Tensor:
        return replace_own(as_rows(self.base, self.own.shape[-2]), self.own)


class _ScaleGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, scale: float) -> torch.Tensor:
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return grad * ctx.scale, None


def scale_grad(x: torch.Tensor, scale: float) -> torch.Tensor:
    """``x`` itself in the forward pass (bit for bit); its gradient multiplied by ``scale``."""
    return _ScaleGrad.apply(x, scale)


def as_rows(x: torch.Tensor, n_rows: int) -> torch.Tensor:
    """``(*B, n_h, d)`` -> ``(*B, n_rows, n_h, d)``: the same joint entry for every critic agent."""
    return x.unsqueeze(-3).expand(*x.shape[:-2], n_rows, *x.shape[-2:])


def _grad_leaves(params: TensorDictParams) -> tuple[list[NestedKey], list[torch.Tensor]]:
    """Keys and tensors of the leaves of ``params`` that require grad, in one walk."""
    keys, leaves = [], []
    for key, p in params.items(True, True):
        if isinstance(p, torch.Tensor) and p.requires_grad:
            keys.append(key)
            leaves.append(p)
    return keys, leaves


@contextlib.contextmanager
def _frozen(params: TensorDictParams, leaves: list[torch.Tensor] | None = None) -> Iterator[None]:
    """The live parameters with ``requires_grad`` off: the same values as ``params.detach()``."""
    leaves = _grad_leaves(params)[1] if leaves is None else leaves
    for p in leaves:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in leaves:
            p.requires_grad_(True)


class MultiGroupLoss(LossModule):
    """Base of :class:`MADDPGLoss`, :class:`M3DDPGLoss` and :class:`RMAACLoss` (not used directly).

    Keys in ``_AcceptedKeys`` are LEAF names applied under every group: ``reward="reward"`` means
    ``("next", g, "reward")`` for every group ``g``.
    """

    @dataclass
    class _AcceptedKeys:
        """Leaf names of the per-group entries, the same under every group.

        Attributes:
            observation: what the actors read (the perturbed s̃ under a ``StatePerturbation``).
            true_observation: the clean s (RMAAC: the adversaries' input and the s of f(s, b)).
            action: the agents' actions a.
            reward: ``("next", g, reward)``, shape ``(*B, n_g, 1)``.
            done: ``("next", g, done)``.
            terminated: ``("next", g, terminated)``; only termination stops bootstrapping
                (truncation does not). If the group has none, the root ``("next", terminated)`` is
                expanded to the group (VMAS puts done flags at the root).
            state_action_value: the critics' output leaf.
            action_param: the actors' pre-squash output (``make_actors`` writes it), penalised by
                ``actor_reg``.
        """

        observation: NestedKey = "observation"
        true_observation: NestedKey = "true_observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        state_action_value: NestedKey = "state_action_value"
        action_param: NestedKey = "action_param"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator: ValueEstimators = ValueEstimators.TD0

    actor_network: nn.ModuleDict
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    value_network: nn.ModuleDict
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        actors: Mapping[str, TensorDictModuleBase],
        critics: Mapping[str, TensorDictModuleBase],
        *,
        loss_function: str = "l2",
        actor_reg: float = 1e-3,
    ) -> None:
        super().__init__()
        if isinstance(actor_reg, bool) or not isinstance(actor_reg, (int, float)) or not math.isfinite(actor_reg) or actor_reg < 0:
            raise ValueError(f"actor_reg must be a finite number >= 0, got {actor_reg!r}")
        self.actor_reg = float(actor_reg)
        if not isinstance(actors, Mapping) or not actors:
            raise ValueError("actors must be a non-empty mapping group -> actor module")
        if not isinstance(critics, Mapping) or set(critics) != set(actors):
            got = sorted(critics) if isinstance(critics, Mapping) else type(critics).__name__
            raise ValueError(f"critics must map the same groups as actors ({sorted(actors)}), got {got}")
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"loss_function must be one of {LOSS_FUNCTIONS}, got {loss_function!r}")
        self.groups = list(actors)
        self.loss_function = loss_function
        self.convert_to_functional(nn.ModuleDict(dict(actors)), "actor_network", create_target_params=True)
        self.convert_to_functional(
            nn.ModuleDict({g: critics[g] for g in self.groups}), "value_network", create_target_params=True
        )
        self._layout_checked = False
        self._in_keys = None

    # ------------------------------------------------------------------ keys and layout
    def _gk(self, group: str, leaf: NestedKey) -> NestedKey:
        return unravel_key((group, leaf))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._layout_checked = False
        self._in_keys = None
        if self._value_estimator is not None:
            for g, est in self._value_estimator.items():
                est.set_keys(**self._estimator_keys(g))

    def _estimator_keys(self, g: str) -> dict[str, NestedKey]:
        k = self.tensor_keys
        return {
            "value": self._gk(g, k.state_action_value),
            "reward": self._gk(g, k.reward),
            "done": self._gk(g, k.done),
            "terminated": self._gk(g, k.terminated),
        }

    def _check_layout(self) -> None:
        """Raises ValueError when the modules' keys do not fit the tensordict layout (docs/design.md)."""
        if not self._layout_checked:
            self._validate_layout()
            self._layout_checked = True

    def _validate_layout(self) -> None:
        k = self.tensor_keys
        for g in self.groups:
            actor, critic = self.actor_network[g], self.value_network[g]
            if self._gk(g, k.action) not in [unravel_key(o) for o in actor.out_keys]:
                raise ValueError(f"actor of group {g!r} must write {self._gk(g, k.action)}, its out_keys are {actor.out_keys}")
            if self._gk(g, k.state_action_value) not in [unravel_key(o) for o in critic.out_keys]:
                raise ValueError(
                    f"critic of group {g!r} must write {self._gk(g, k.state_action_value)}, its out_keys are {critic.out_keys}"
                )
            critic_in = {unravel_key(i) for i in critic.in_keys}
            for key in self._required_critic_inputs(g):
                if key not in critic_in:
                    raise ValueError(
                        f"critic of group {g!r} must be centralised over all groups and read {key}; "
                        f"its in_keys are {critic.in_keys} (use torchrl_mgspa.modules.critics.make_critics)"
                    )

    def _required_critic_inputs(self, g: str) -> list[NestedKey]:
        """The joint inputs critic ``g`` must read (every group's action; RMAAC: and b, if it reads any)."""
        return [self._gk(h, self.tensor_keys.action) for h in self.groups]

    def _action_key_groups(self) -> dict[NestedKey, str]:
        """critic in_key -> group, for the keys that hold actions (replaced by π in the losses)."""
        return {self._gk(h, self.tensor_keys.action): h for h in self.groups}

    def _set_in_keys(self) -> None:
        keys = set()
        for g in self.groups:
            for key in self.actor_network[g].in_keys:
                keys.add(unravel_key(key))
                keys.add(unravel_key(("next", key)))
            for key in self.value_network[g].in_keys:
                keys.add(unravel_key(key))
                keys.add(unravel_key(("next", key)))
            for leaf in (self.tensor_keys.reward, self.tensor_keys.done, self.tensor_keys.terminated):
                keys.add(unravel_key(("next", g, leaf)))
        self._in_keys = sorted(keys, key=str)

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    # ------------------------------------------------------------------ parameter groups
    @staticmethod
    def _trainable(params: TensorDictParams) -> list[nn.Parameter]:
        return [p for p in params.values(True, True) if isinstance(p, nn.Parameter)]

    def actor_parameters(self) -> list[nn.Parameter]:
        """The agents' policy parameters θ (one optimiser, the paper's lr 0.01)."""
        return self._trainable(self.actor_network_params)

    def critic_parameters(self) -> list[nn.Parameter]:
        """The critics' parameters (one optimiser, lr 0.01)."""
        return self._trainable(self.value_network_params)

    # ------------------------------------------------------------------ value estimator
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """Builds one TD(0) estimator per group (``self.value_estimator[g]``).

        Only TD(0) is supported: replay-buffer samples are single transitions, and the next value is
        computed by the loss (target actors, all groups' actions, M3DDPG's minimax step), then passed
        to ``value_estimate(..., next_value=...)`` as in torchrl's TD3 loss.

        Args:
            value_type: ``ValueEstimators.TD0`` (default) or ``"TD0"``.
            **hyperparams: forwarded to :class:`~torchrl.objectives.value.TD0Estimator`;
                ``gamma`` defaults to 0.95 (the paper's Table tab_para).

        Returns:
            self.
        """
        if value_type is None:
            value_type = self.default_value_estimator
        if not _is_value_type(value_type, ValueEstimators.TD0):
            raise ValueError(f"value_type must be ValueEstimators.TD0 (the only one supported), got {value_type!r}")
        hp = {"gamma": DEFAULT_GAMMA, **hyperparams}
        hp.pop("value_network", None)
        self.value_type = ValueEstimators.TD0
        estimators = nn.ModuleDict()
        for g in self.groups:
            est = TD0Estimator(value_network=None, **hp)
            est.set_keys(**self._estimator_keys(g))
            estimators[g] = est
        self._value_estimator = estimators
        return self

    @property
    def gamma(self) -> float:
        return float(self.value_estimator[self.groups[0]].gamma)

    # ------------------------------------------------------------------ functional calls
    def _params_context(self, params: TensorDictParams):
        """Runs the modules with ``params``.

        The modules already hold the live parameters (``convert_to_functional`` wraps the very same
        ``nn.Parameter`` objects), so the live set needs no swap, and a detached live set is the live
        one with ``requires_grad`` off. Only other sets (the targets) go through ``to_module``, whose
        tensordict bookkeeping costs more than a 2×64 network's forward (docs/performance.md).
        """
        cache = self.__dict__.get("_cache", {})
        for name, detached in self._DETACHED_CACHE.items():
            live = self._modules.get(name + "_params")  # registered TensorDictParams
            if live is None:
                continue
            if params is live:
                return contextlib.nullcontext()
            if detached is not None and params is cache.get(detached):
                # The leaf list is taken once per parameter set (walking the tensordict every call
                # costs ~0.1 ms); it is the set of trainable tensors, fixed at construction.
                leaves = self.__dict__.setdefault("_frozen_leaves", {})
                cached = leaves.get(name)
                # Retaken when empty (taken while already frozen) or when the live leaves were
                # replaced (e.g. a device move): the first key's tensor is checked.
                if not cached or live.get(cached[0]) is not cached[1][0]:
                    keys, grad_leaves = _grad_leaves(live)
                    cached = (keys[0], grad_leaves) if keys else None
                    if cached is None:
                        return _frozen(live, [])
                    leaves[name] = cached
                return _frozen(live, cached[1])
        return None

    def _target_modules(self, params: TensorDictParams) -> nn.ModuleDict | None:
        """A private copy of the modules that HOLDS the target parameters ``params``, or None if
        ``params`` is no target set.

        ``params.to_module(...)`` around every target call costs about 0.15-0.2 ms on this machine
        (more than a 2×64 forward at batch 8; docs/performance.md). The copy is made once: its
        tensors are the target set's own leaves, so SoftUpdate's and ``load_state_dict``'s in-place
        writes reach it. If the leaves are ever replaced (``loss.to(...)``), the copy is rebuilt.
        It lives in ``__dict__``, so it is neither a submodule nor part of the state dict.
        """
        for name in self._DETACHED_CACHE:
            target = self._modules.get(f"target_{name}_params")
            if target is None or params is not target:
                continue
            cache = self.__dict__.setdefault("_target_copies", {})
            entry = cache.get(name)
            if entry is not None:
                modules, probe_key, probe = entry
                if target.get(probe_key) is probe:
                    return modules
            modules = copy.deepcopy(getattr(self, name))
            target.to_module(modules, return_swap=False)
            probe_key = next(iter(target.keys(True, True)))
            cache[name] = (modules, probe_key, target.get(probe_key))
            return modules
        return None

    def _resolve(self, modules: nn.ModuleDict, params: TensorDictParams):
        """``(modules to call, context)`` that run ``modules`` with ``params``."""
        ctx = self._params_context(params)
        if ctx is not None:
            return modules, ctx
        copies = self._target_modules(params)
        if copies is not None:
            return copies, contextlib.nullcontext()
        return modules, params.to_module(modules, preserve_module_state=False)

    #: module name -> the ``_cache_values`` key of its detached parameters (torchrl's naming)
    _DETACHED_CACHE = {
        "actor_network": "_cached_detached_actor_params",
        "value_network": "_cached_detached_value_params",
        "adversary_network": None,
    }

    def _run(
        self,
        modules: nn.ModuleDict,
        params: TensorDictParams,
        g: str,
        src: TensorDictBase,
        overrides: Mapping[NestedKey, torch.Tensor] | None = None,
    ) -> TensorDictBase:
        """Runs ``modules[g]`` with ``params`` on a new tensordict holding the entries it reads from ``src``.

        ``overrides`` (nested key -> tensor) replace inputs; ``src`` is never written to. Modules run
        with ``ExplorationType.DETERMINISTIC``: exploration noise (torchrl's exploration modules, the
        state adversaries' own noise) belongs to data collection, not to the losses' gradients.
        """
        modules, ctx = self._resolve(modules, params)
        module = modules[g]
        td = TensorDict({}, batch_size=src.batch_size, device=src.device)
        for key in module.in_keys:
            value = src.get(key, None)
            if value is not None:
                td.set(key, value)
        for key, value in (overrides or {}).items():
            td.set(key, value)
        with ctx, set_exploration_type(ExplorationType.DETERMINISTIC):
            return module(td)

    def _actions(
        self,
        params: TensorDictParams,
        src: TensorDictBase,
        overrides: Mapping[str, Mapping[NestedKey, torch.Tensor]] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Every group's action π_g under ``params``; ``overrides[g]`` replaces some of group g's actor inputs."""
        out = {}
        self._last_action_params = {}
        for g in self.groups:
            ov = overrides.get(g) if overrides is not None else None
            modules, ctx = self._resolve(self.actor_network, params)
            keys = direct_actor_keys(modules[g])
            if keys is not None and unravel_key(keys[1]) == self._gk(g, self.tensor_keys.action_param) \
                    and unravel_key(keys[2]) == self._gk(g, self.tensor_keys.action):
                # make_actors' layout: the network and the squash called directly. The tensordict
                # module path (a new TensorDict, dispatch, TensorDict.from_any on every output) costs
                # about as much as the 2x64 network's forward (docs/performance.md); the values are
                # the same tensors (tests/test_direct_paths.py checks it against the module path).
                key = unravel_key(keys[0])
                given = {unravel_key(k): v for k, v in ov.items()} if ov else {}
                x = given[key] if key in given else src.get(key)
                with ctx:
                    out[g], self._last_action_params[g] = direct_actor_call(modules[g], x)
                continue
            td = self._run(self.actor_network, params, g, src, ov)
            out[g] = td.get(self._gk(g, self.tensor_keys.action))
            self._last_action_params[g] = td.get(self._gk(g, self.tensor_keys.action_param), None)
        return out

    def _actor_penalty(self, nb: int) -> torch.Tensor | float:
        """openai/maddpg's actor regulariser, ``actor_reg · Σ_i mean(pre-squash output_i²)``.

        Without it the deterministic actors drive their tanh into saturation within a few update
        rounds (lr 0.01, 20 iteration steps per minibatch), after which the actions no longer depend
        on the observation and no state perturbation can matter. Uses the pre-squash outputs of the
        last :meth:`_actions` call.
        """
        if self.actor_reg == 0:
            return 0.0
        total = 0.0
        for g, param in self._last_action_params.items():
            if param is None:
                raise ValueError(
                    f"actor_reg={self.actor_reg} needs the actor of group {g!r} to write "
                    f"{self._gk(g, self.tensor_keys.action_param)} (its pre-squash output); pass actor_reg=0 otherwise"
                )
            per_agent = param.pow(2).mean(-1)  # (*B, n)
            total = total + per_agent.mean(dim=tuple(range(nb))).sum()
        return self.actor_reg * total

    def _q(self, params: TensorDictParams, g: str, src: TensorDictBase, overrides: Mapping[NestedKey, torch.Tensor]) -> torch.Tensor:
        """q_g with ``params``: critic inputs from ``overrides`` (shared or per-row), else from ``src``."""
        modules, ctx = self._resolve(self.value_network, params)
        critic = modules[g]
        # The actor steps evaluate the frozen live critic: parts of its first layer that stay fixed
        # over an update round's steps are computed once (see _cached_first_layer).
        frozen = params is self.__dict__.get("_cache", {}).get("_cached_detached_value_params")
        slots = {unravel_key(k): v for k, v in overrides.items() if isinstance(v, OwnSlot)}
        use_slots = bool(slots) and frozen and hasattr(critic, "supports_own_slots") and critic.supports_own_slots(list(slots))
        td = TensorDict({}, batch_size=src.batch_size, device=src.device)
        for key in critic.in_keys:
            key = unravel_key(key)
            value = overrides[key] if key in overrides else src.get(key)
            if isinstance(value, OwnSlot):
                value = value.base if use_slots else value.rows()
            td.set(key, value)
        with ctx:
            if use_slots:
                keys = [unravel_key(k) for k in critic.in_keys]
                static = self._cached_first_layer(g, "own_slots", td, keys, lambda: critic.own_slot_static(td, list(slots)))
                if static is not None:
                    critic.forward_with_own_slots(td, static, {k: v.own for k, v in slots.items()})
                    return td.get(self._gk(g, self.tensor_keys.state_action_value))
                for key, v in slots.items():  # (first sight of this batch, or a base with a gradient)
                    td.set(key, v.rows())
            static = None
            if frozen and getattr(critic, "supports_static", False):
                keys = [unravel_key(k) for k in critic.static_keys]
                if not any(k in overrides for k in keys):
                    static = self._cached_first_layer(g, "static", td, keys, lambda: critic.static_features(td))
            if static is None:
                critic(td)
            else:
                critic.forward_with_static(td, static)
        return td.get(self._gk(g, self.tensor_keys.state_action_value))

    def _cached_first_layer(self, g: str, kind: str, td: TensorDictBase, keys, compute) -> torch.Tensor | None:
        """``compute()`` (a first-layer product of critic g over the inputs ``keys`` of ``td``), reused
        while those inputs and the critic are unchanged; None (evaluate the plain way) the first time
        inputs are seen, or if one carries a gradient.

        In an update round the critic is stepped first and then frozen for the ``iterations`` actor
        (and state-adversary) steps on the SAME minibatch, so the products of its first layer with
        the minibatch's entries are the same in every one of them. The reuse is keyed on the input
        tensors themselves and on the version counters of those tensors and of every critic
        parameter (an optimiser step, ``load_state_dict`` or any in-place write bumps them), so a
        changed critic or a new minibatch recomputes it.
        """
        inputs = tuple(td.get(k) for k in keys)
        if any(t.requires_grad for t in inputs):
            return None
        frozen = self.__dict__.get("_frozen_leaves", {}).get("value_network")
        if not frozen:
            return None
        stamp = (tuple(t._version for t in inputs), tuple(p._version for p in frozen[1]))
        cache = self.__dict__.setdefault("_first_layer_cache", {})
        hit = cache.get((g, kind))
        same = hit is not None and hit[0] == stamp and hit[2] is frozen[1] and all(a is b for a, b in zip(hit[1], inputs))
        if same and hit[3] is not None:
            return hit[3]
        if not same:
            # First sight of these inputs: plain evaluation. Only a SECOND call on the same inputs
            # (the second actor step of a round) pays for the product, so rounds of a single actor
            # step (W1/W2-style schedules) do no extra work.
            cache[(g, kind)] = (stamp, inputs, frozen[1], None)
            return None
        with torch.no_grad():
            value = compute()
        cache[(g, kind)] = (stamp, inputs, frozen[1], value)
        return value

    def _done_flags(self, tensordict: TensorDictBase, g: str, like: torch.Tensor) -> TensorDict:
        """``("next", g, reward/done/terminated)`` for the TD(0) estimator; root flags expanded if the group has none."""
        k = self.tensor_keys
        nxt = tensordict.get("next")
        out = TensorDict({}, batch_size=tensordict.batch_size, device=tensordict.device)
        out.set(("next", *self._gk(g, k.reward)), nxt.get(self._gk(g, k.reward)))
        for leaf in (k.done, k.terminated):
            key = self._gk(g, leaf)
            flag = nxt.get(key, None)
            if flag is None:
                root = nxt.get(leaf, None)
                if root is None:
                    raise KeyError(f"neither ('next', {key}) nor ('next', {leaf!r}) is in the tensordict")
                flag = root.unsqueeze(-2).expand(like.shape) if root.ndim == like.ndim - 1 else root.expand(like.shape)
            out.set(("next", *key), flag)
        return out

    def _td_target(self, tensordict: TensorDictBase, g: str, next_value: torch.Tensor) -> torch.Tensor:
        flags = self._done_flags(tensordict, g, next_value)
        return self.value_estimator[g].value_estimate(flags, next_value=next_value)

    def _reduce_per_agent(self, x: torch.Tensor, batch_dims: int) -> torch.Tensor:
        """Mean over the batch, SUM over agents: agent i's network gets exactly the gradient of its own loss."""
        return x.mean(dim=tuple(range(batch_dims))).sum() if batch_dims else x.sum()

    def _critic_loss_terms(self, pred: torch.Tensor, target: torch.Tensor, batch_dims: int) -> torch.Tensor:
        return self._reduce_per_agent(distance_loss(pred, target.detach(), loss_function=self.loss_function), batch_dims)

    # ------------------------------------------------------------------ critic loss (all three losses)
    def _next_joint_inputs(self, nxt: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        """Joint critic inputs at s' from the target policies (MADDPG: every group's π'_g(o'_g))."""
        actions = self._actions(self.target_actor_network_params, nxt)
        return {self._gk(h, self.tensor_keys.action): a for h, a in actions.items()}

    def _target_inputs(
        self, g: str, nxt: TensorDictBase, joint: dict[NestedKey, torch.Tensor]
    ) -> dict[NestedKey, torch.Tensor]:
        """Critic-g inputs of the target value; M3DDPG moves the other agents' actions here."""
        return joint

    def _next_value(self, g: str, nxt: TensorDictBase, joint: dict[NestedKey, torch.Tensor]) -> torch.Tensor:
        """q'_g at s' (no grad) given the target policies' joint inputs; M3DDPG evaluates its attack here."""
        return self._q(self.target_value_network_params, g, nxt, self._target_inputs(g, nxt, joint))

    def value_targets(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """TD(0) targets y_g = r_g + γ (1 − terminated_g) q'_g(s', ...) per group, shape ``(*B, n_g, 1)``, no grad.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            ``dict[group, Tensor]``.
        """
        self._check_layout()
        nxt = tensordict.get("next")
        out = {}
        with torch.no_grad():
            joint = self._next_joint_inputs(nxt)
            for g in self.groups:
                out[g] = self._td_target(tensordict, g, self._next_value(g, nxt, joint))
        return out

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Critic loss Σ_g Σ_i mean_batch ℓ(q_i(s, a[, b]), y_i) with the buffer's a (and b), and diagnostics.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            ``(loss, metadata)``; the metadata (``pred_value``, ``target_value``, ``td_error``, overall
            and per group) is detached.
        """
        targets = self.value_targets(tensordict)
        nb = tensordict.batch_dims
        total = 0.0
        meta: dict = {}
        preds, tgts, errs = [], [], []
        for g in self.groups:
            pred = self._q(self.value_network_params, g, tensordict, {})
            total = total + self._critic_loss_terms(pred, targets[g], nb)
            with torch.no_grad():
                err = (pred.detach() - targets[g]).pow(2)
                meta[g] = {"pred_value": pred.detach().mean(), "target_value": targets[g].mean(), "td_error": err.mean()}
                preds.append(pred.detach().reshape(-1))
                tgts.append(targets[g].reshape(-1))
                errs.append(err.reshape(-1))
        meta["pred_value"] = torch.cat(preds).mean()
        meta["target_value"] = torch.cat(tgts).mean()
        meta["td_error"] = torch.cat(errs).mean()
        return total, meta

    @property
    @_cache_values
    def _cached_detached_value_params(self):
        return self.value_network_params.detach()

    @property
    @_cache_values
    def _cached_detached_actor_params(self):
        return self.actor_network_params.detach()
