"""Machinery shared by the three losses: many groups, centralised critics, per-agent joint inputs.

torchrl's DDPGLoss handles one group whose critic sees only that group. Here the critic of every
agent of every group reads all groups' states and actions, so the losses hold
``nn.ModuleDict``s of per-group modules, made functional with ``convert_to_functional`` so that
:class:`~torchrl.objectives.SoftUpdate` finds ``target_actor_network_params`` and
``target_value_network_params`` (and RMAAC's ``target_adversary_network_params``).
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _cache_values, default_value_kwargs, distance_loss
from torchrl.objectives.value import TD0Estimator, TD1Estimator, TDLambdaEstimator

from torchrl_mgspa.modules.actors import direct_actor_call, direct_actor_keys
from torchrl_mgspa.modules.critics import CentralisedCritic

__all__ = ["GroupValueEstimator", "MissingEntryError", "MultiGroupLoss", "OwnSlot"]

LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
#: accepted values of ``reduction=`` (torchrl's losses accept the same three)
REDUCTIONS = ("mean", "sum", "none")
#: γ of the paper's Table tab_para; torchrl's generic TD(0) default (0.99) is not the paper's.
DEFAULT_GAMMA = 0.95
#: tensor keys that are not per group: written at the sample's root, one value per sample
ROOT_KEYS = ("priority",)
#: torchrl's value types: the estimator class of those these losses support, else why not
VALUE_TYPES: dict[ValueEstimators, type | str] = {
    ValueEstimators.TD0: TD0Estimator,
    ValueEstimators.TD1: TD1Estimator,
    ValueEstimators.TDLambda: TDLambdaEstimator,
    ValueEstimators.GAE: "GAE estimates the advantage of a state value V(s) for a stochastic on-policy actor; "
                         "these losses learn action values q(s, a) for deterministic actors from replay",
    ValueEstimators.MAGAE: "MAGAE is GAE per agent: it needs a state value V(s) and on-policy data; these losses "
                           "learn action values q(s, a) from replay",
    ValueEstimators.VTrace: "V-trace weights returns by the behaviour policy's action log-probabilities, which "
                            "deterministic actors do not have",
}


def _value_type(value_type: ValueEstimators | str) -> ValueEstimators:
    """``value_type`` as a :class:`ValueEstimators` member (names such as ``"TD0"`` or ``"tdlambda"`` too)."""
    if isinstance(value_type, ValueEstimators):
        return value_type
    if isinstance(value_type, str):
        for member in ValueEstimators:
            if value_type.upper() == member.name.upper():
                return member
    names = ", ".join(m.name for m in VALUE_TYPES)
    raise ValueError(f"value_type must be a torchrl ValueEstimators member or its name ({names}), got {value_type!r}")


class MissingEntryError(KeyError):
    """A sample lacks an entry a loss reads; the message names the entry, its reader and how to provide it."""

    def __init__(self, key: NestedKey, reader: str, hint: str) -> None:
        super().__init__(key)
        self.key, self.reader, self.hint = key, reader, hint

    def under_next(self) -> MissingEntryError:
        """The same error for the entry under ``"next"`` (the reader looked inside ``sample["next"]``)."""
        key = self.key if isinstance(self.key, tuple) else (self.key,)
        return MissingEntryError(("next", *key), self.reader, self.hint)

    def __str__(self) -> str:
        return f"the sample has no entry {self.key!r}, which {self.reader} reads; {self.hint}"


def missing_entry_hint(key: NestedKey) -> str:
    """How to provide a missing entry ``key`` (from its last name)."""
    leaf = key[-1] if isinstance(key, tuple) else key
    if leaf in ("true_observation", "perturbation"):
        return ("torchrl_mgspa.transforms.StatePerturbation writes (g, 'true_observation') and "
                "(g, 'perturbation'): append it to the env (attack='none' for a clean run), or build the critics "
                "on an entry the sample has (make_critics(..., state_key='observation')) and point the loss at it "
                "(loss.set_keys(true_observation='observation'))")
    return ("collect the samples from an env that writes it, or tell the loss where it is with "
            "loss.set_keys(<name>=<leaf name, or a full key starting with the group>)")


class GroupValueEstimator(nn.Module):
    """One torchrl value estimator per group behind one object, as a torchrl loss holds one estimator.

    The losses compute every group's next value themselves (target actors of all groups, M3DDPG's
    minimax step, RMAAC's state adversaries), so :meth:`value_estimate` takes them as
    ``next_value``, as torchrl's TD3 loss passes ``next_value`` to its estimator.

    Args:
        estimators: ``dict[group, estimator]``, each with its group's full reward/done/terminated keys.
        value_type: the :class:`~torchrl.objectives.utils.ValueEstimators` member they implement.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives.utils import ValueEstimators
        >>> from torchrl.objectives.value import TD0Estimator
        >>> td0 = TD0Estimator(gamma=0.9, value_network=None)
        >>> td0.set_keys(reward=("agents", "reward"), done=("agents", "done"), terminated=("agents", "terminated"))
        >>> est = GroupValueEstimator({"agents": td0}, ValueEstimators.TD0)
        >>> flags = torch.zeros(4, 2, 1, dtype=torch.bool)
        >>> td = TensorDict({"next": {"agents": {"reward": torch.ones(4, 2, 1), "done": flags,
        ...                                      "terminated": flags}}}, [4])
        >>> est.value_estimate(td, next_value={"agents": torch.ones(4, 2, 1)})["agents"][0, 0]
        tensor([1.9000])
    """

    def __init__(self, estimators: Mapping[str, nn.Module], value_type: ValueEstimators) -> None:
        super().__init__()
        self.estimators = nn.ModuleDict(dict(estimators))
        self.value_type = value_type

    def __getitem__(self, group: str) -> nn.Module:
        return self.estimators[group]

    def __iter__(self) -> Iterator[str]:
        return iter(self.estimators)

    def items(self):
        return self.estimators.items()

    @property
    def gamma(self) -> float:
        """γ, the same for every group."""
        return float(next(iter(self.estimators.values())).gamma)

    def value_estimate(
        self, tensordict: TensorDictBase, *, next_value: Mapping[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """Every group's value target from its ``next_value``.

        Args:
            tensordict: holds ``("next", *key)`` for each group's full reward, done and terminated
                key; TD(1) and TD(λ) read its last batch dimension as time.

        Keyword Args:
            next_value: ``dict[group, tensor]``, the value at s' of each group's agents, ``(*B, n_g, 1)``.

        Returns:
            ``dict[group, tensor]`` shaped like ``next_value``.
        """
        return {g: self.estimators[g].value_estimate(tensordict, next_value=v) for g, v in next_value.items()}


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

    The MADDPG and RMAAC actor losses pass their own group's action (and perturbation) this way,
    ``base`` being the sample's entry. Inside :meth:`MultiGroupLoss.frozen_critic` a
    :class:`~torchrl_mgspa.modules.critics.CentralisedCritic` then multiplies only the own entries
    per step (:meth:`~torchrl_mgspa.modules.critics.CentralisedCritic.forward_with_own_slots`);
    otherwise the critic gets the materialised rows.
    """

    base: torch.Tensor
    own: torch.Tensor

    def rows(self) -> torch.Tensor:
        return replace_own(as_rows(self.base, self.own.shape[-2]), self.own)


@dataclass
class _FrozenRound:
    """What :meth:`MultiGroupLoss.frozen_critic` holds while open: its minibatch, and the critics'
    first-layer products on it, by ``(group, kind, keys)``, made at their first use."""

    batch: TensorDictBase
    products: dict = field(default_factory=dict)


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


@contextlib.contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    """The module's parameters with ``requires_grad`` off: the same values as its detached parameters."""
    leaves = [p for p in module.parameters() if p.requires_grad]
    for p in leaves:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in leaves:
            p.requires_grad_(True)


class MultiGroupLoss(LossModule):
    """Base of :class:`MADDPGLoss`, :class:`M3DDPGLoss` and :class:`RMAACLoss` (not used directly).

    Keys (:meth:`set_keys`): the entries of every group have the same leaf name by default
    (``reward="reward"`` means ``("next", g, "reward")`` for every group ``g``). ``set_keys`` takes
    either a leaf name, which then applies under every group, or a full nested key starting with
    a group's name, as torchrl and BenchMARL write them (``reward=("agents", "reward")``), which sets
    that group's key only. Reward, done and terminated keys are read under ``"next"``, as in torchrl.
    Anything else is refused. :meth:`group_key` tells the full key of a group.

    Reduction: every loss sums over agents and groups (agent i's network then gets exactly the
    gradient of its own loss) and reduces over the batch dimensions with ``reduction``: ``"mean"``
    (the paper's), ``"sum"``, or ``"none"`` (one value per sample, shape ``batch_size``).

    Priority: :meth:`loss_value` writes the per-sample priority max over groups and agents of
    |q_i − y_i| into the sample under ``tensor_keys.priority`` (``"td_error"``), so that torchrl's
    ``PrioritizedSampler`` can use it (``rb.update_tensordict_priority(sample)``). The max makes a
    sample as urgent as its worst-fitted agent: a mean would dilute one badly fitted agent among many.
    """

    @dataclass
    class _AcceptedKeys:
        """Leaf names of the per-group entries (the same under every group), and the priority key.

        A group given a full key with :meth:`MultiGroupLoss.set_keys` reads that key instead of
        ``(group, leaf)``; :meth:`MultiGroupLoss.group_key` tells which key a group reads.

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
            priority: where :meth:`MultiGroupLoss.loss_value` writes the per-sample priority, at the
                sample's root (not per group); torchrl's default ``"td_error"``.
        """

        observation: NestedKey = "observation"
        true_observation: NestedKey = "true_observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        state_action_value: NestedKey = "state_action_value"
        action_param: NestedKey = "action_param"
        priority: NestedKey = "td_error"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator: ValueEstimators = ValueEstimators.TD0

    actor_network: nn.ModuleDict
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    value_network: nn.ModuleDict
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    #: the loss entries of :meth:`forward`, before the diagnostics
    _LOSS_KEYS: tuple[str, ...] = ("loss_actor", "loss_value")
    #: diagnostics of :meth:`forward` over every group, and per group under ``(group, name)``
    _DIAGNOSTICS: tuple[str, ...] = ("pred_value", "target_value", "td_error")
    _GROUP_DIAGNOSTICS: tuple[str, ...] = ("pred_value", "target_value", "td_error", "actor_value")

    def __init__(
        self,
        actors: Mapping[str, TensorDictModuleBase],
        critics: Mapping[str, TensorDictModuleBase],
        *,
        loss_function: str = "l2",
        actor_reg: float = 1e-3,
        reduction: str = "mean",
        delay_actor: bool = True,
        delay_value: bool = True,
    ) -> None:
        super().__init__()
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        for name, value in (("delay_actor", delay_actor), ("delay_value", delay_value)):
            if value is not True:
                # The target values of these algorithms are defined by the target networks: π' for the
                # next actions of every group (Lowe et al.), q' for the next values.
                raise ValueError(
                    f"{name} must be True (the only supported value): the target value of these losses is taken "
                    f"with target {'actors' if name == 'delay_actor' else 'critics'}, which SoftUpdate moves; "
                    f"got {value!r}")
        self.reduction = reduction
        self.delay_actor = self.delay_value = True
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
        self._build_target_modules()
        #: the open frozen_critic round, if any
        self._frozen: _FrozenRound | None = None
        #: name -> {group: full key} for the groups given a full key by set_keys
        self._group_keys: dict[str, dict[str, NestedKey]] = {}
        self._layout_checked = False
        self._in_keys = None
        self.out_keys = self._declared_out_keys()

    def _declared_out_keys(self) -> list[NestedKey]:
        """What :meth:`forward` returns: the losses, the diagnostics over all groups, then per group."""
        per_group = [(g, name) for g in self.groups for name in self._GROUP_DIAGNOSTICS]
        return [*self._LOSS_KEYS, *self._DIAGNOSTICS, *per_group]

    def _forward_output(self, losses: Mapping[str, torch.Tensor], *metadata: Mapping) -> TensorDict:
        """The TensorDict of :meth:`forward`: ``losses`` and the declared diagnostics of ``metadata``
        (later dicts add to the groups' entries of earlier ones), exactly ``out_keys``."""
        merged: dict = dict(losses)
        for meta in metadata:
            for key, value in meta.items():
                if key in self.groups:
                    merged.setdefault(key, {}).update(value)
                else:
                    merged.setdefault(key, value)
        # (select: the metadata may hold more than forward declares, e.g. M3DDPG's closed-form counts)
        return TensorDict(merged, batch_size=[]).select(*self.out_keys)

    # ------------------------------------------------------------------ keys and layout
    def _gk(self, group: str, name: str) -> NestedKey:
        """The full key group ``group`` reads for the tensor key ``name`` (reward/done/terminated: under ``"next"``)."""
        given = self._group_keys.get(name)
        if given is not None and group in given:
            return given[group]
        return unravel_key((group, getattr(self.tensor_keys, name)))

    def group_key(self, group: str, name: str) -> NestedKey:
        """The full nested key of tensor key ``name`` for ``group`` (reward, done and terminated keys are
        read under ``"next"``; the priority key is not per group).

        Examples:
            >>> loss.set_keys(reward=("agent", "team_reward"))  # doctest: +SKIP
            >>> loss.group_key("agent", "reward"), loss.group_key("adversary", "reward")  # doctest: +SKIP
            (('agent', 'team_reward'), ('adversary', 'reward'))
        """
        if group not in self.groups:
            raise ValueError(f"group must be one of {self.groups}, got {group!r}")
        if name in ROOT_KEYS or name not in self._AcceptedKeys.__dataclass_fields__:
            per_group = [f for f in self._AcceptedKeys.__dataclass_fields__ if f not in ROOT_KEYS]
            raise ValueError(f"name must be one of the per-group tensor keys {per_group}, got {name!r}")
        return self._gk(group, name)

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Sets the tensordict keys the loss reads (and the priority key it writes).

        Each value is a leaf name, used under every group (``reward="r"``: ``("next", g, "r")`` for
        every g), or a full nested key starting with a group's name (``reward=("agents", "r")``: group
        ``"agents"`` reads ``("next", "agents", "r")``; the other groups keep theirs). ``None`` resets
        the default leaf for every group. ``priority`` is a key at the sample's root, taken as given.
        Every value is checked before any is set; a refused one raises ValueError and sets none.

        Examples:
            >>> loss.set_keys(reward=("agents", "reward"), done=("agents", "done"))  # doctest: +SKIP
        """
        fields = self._AcceptedKeys.__dataclass_fields__
        parsed = {}
        for name, value in kwargs.items():
            if name not in fields:
                raise ValueError(f"{name} is not an accepted tensordict key. Accepted keys are: {list(fields)}.")
            parsed[name] = self._parse_key(name, value)
        for name, (group, key) in parsed.items():
            if group is None:
                setattr(self.tensor_keys, name, key)
                self._group_keys.pop(name, None)
            else:
                self._group_keys.setdefault(name, {})[group] = key
        self._forward_value_estimator_keys(**kwargs)

    def _parse_key(self, name: str, value: NestedKey | None) -> tuple[str | None, NestedKey]:
        """``(None, leaf)`` for a key of every group, ``(group, full key)`` for one group's key."""
        default = getattr(self.default_keys(), name)
        if value is None:
            return None, default
        if name in ROOT_KEYS:
            allowed = f"a key at the sample's root, e.g. {name}={default!r}"
        else:
            allowed = (f"a leaf name (used under every group, e.g. {name}={default!r}) or a full key starting with "
                       f"one of the groups {self.groups} (e.g. {name}={(self.groups[0], default)!r})")
        if not isinstance(value, (str, tuple)) or not value or \
                (isinstance(value, tuple) and not all(isinstance(v, str) and v for v in value)):
            raise ValueError(f"set_keys({name}={value!r}): a key is a string or a tuple of strings; give {allowed}")
        key = unravel_key(value)
        if name in ROOT_KEYS:
            return None, key
        if isinstance(key, str):
            if key in self.groups:
                raise ValueError(f"set_keys({name}={value!r}): {key!r} is the name of a group, not an entry in it; "
                                 f"give {allowed}")
            return None, key
        if key[0] in self.groups and len(key) > 1:
            return key[0], key
        why = (f"{key[0]!r} is not a group of this loss" if key[0] != "next" else
               "reward, done and terminated keys are read under 'next' already and the other keys are not; "
               "leave 'next' out")
        raise ValueError(f"set_keys({name}={value!r}): {why}; give {allowed}")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._layout_checked = False
        self._in_keys = None
        if self._value_estimator is not None:
            for g, est in self._value_estimator.items():
                est.set_keys(**self._estimator_keys(g))

    def _estimator_keys(self, g: str) -> dict[str, NestedKey]:
        return {name: self._gk(g, field) for name, field in (
            ("value", "state_action_value"), ("reward", "reward"), ("done", "done"), ("terminated", "terminated"))}

    @staticmethod
    def _entry(src: TensorDictBase, key: NestedKey, reader: str) -> torch.Tensor:
        """``src[key]``; a :class:`MissingEntryError` naming the entry and ``reader`` if it is absent."""
        value = src.get(key, None)
        if value is None:
            raise MissingEntryError(key, reader, missing_entry_hint(key))
        return value

    def _check_layout(self) -> None:
        """Raises ValueError when the modules' keys do not fit the tensordict layout (docs/design.md)."""
        if not self._layout_checked:
            self._validate_layout()
            self._layout_checked = True

    def _validate_layout(self) -> None:
        for g in self.groups:
            actor, critic = self.actor_network[g], self.value_network[g]
            if self._gk(g, "action") not in [unravel_key(o) for o in actor.out_keys]:
                raise ValueError(f"actor of group {g!r} must write {self._gk(g, 'action')}, its out_keys are {actor.out_keys}")
            if self._gk(g, "state_action_value") not in [unravel_key(o) for o in critic.out_keys]:
                raise ValueError(
                    f"critic of group {g!r} must write {self._gk(g, 'state_action_value')}, its out_keys are {critic.out_keys}"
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
        return [self._gk(h, "action") for h in self.groups]

    def _action_key_groups(self) -> dict[NestedKey, str]:
        """critic in_key -> group, for the keys that hold actions (replaced by π in the losses)."""
        return {self._gk(h, "action"): h for h in self.groups}

    def _set_in_keys(self) -> None:
        keys = set()
        for g in self.groups:
            for key in self.actor_network[g].in_keys:
                keys.add(unravel_key(key))
                keys.add(unravel_key(("next", key)))
            for key in self.value_network[g].in_keys:
                keys.add(unravel_key(key))
                keys.add(unravel_key(("next", key)))
            for name in ("reward", "done", "terminated"):
                keys.add(unravel_key(("next", self._gk(g, name))))
        # The actions at s' are never read: the target value takes every group's π'(o') (a
        # collector's samples have none there either; torchrl's select_out_keys needs every in_key).
        for g in self.groups:
            keys.discard(unravel_key(("next", self._gk(g, "action"))))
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
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)

    def make_value_estimator(self, value_type: ValueEstimators | str | None = None, **hyperparams) -> MultiGroupLoss:
        """Builds ``self.value_estimator``: a :class:`GroupValueEstimator` with one torchrl estimator per group.

        The loss computes the next values itself (target actors of every group, M3DDPG's minimax
        step, RMAAC's target state adversaries) and hands them to ``value_estimate(...,
        next_value=...)``, as torchrl's TD3 loss does.

        * ``TD0`` (default): y = r + γ (1 − terminated) q'(s', ...), on any sample (one transition
          per sample is enough; what the Trainer's uniform replay gives).
        * ``TD1`` and ``TDLambda``: the λ-return over the sample's LAST batch dimension, read as time
          (torchrl's convention), cut at ``done``, bootstrapped from q' unless ``terminated``. The
          sample must therefore be shaped ``(*B, T)`` with consecutive steps along T (e.g. a
          ``SliceSampler`` sample reshaped to ``(num_slices, slice_len)``); a one-dimensional sample
          is refused at the first call, since the transitions of a uniform replay sample are not
          consecutive and would be chained into false returns. The returns are not corrected for
          the replayed actions being off-policy (deterministic policies have no likelihood ratio),
          as with torchrl's DDPG and TD3.
        * ``GAE``, ``MAGAE``, ``VTrace`` are refused, with the reason (they need a state value or
          action log-probabilities).

        Args:
            value_type: a :class:`~torchrl.objectives.utils.ValueEstimators` member or its name.
            **hyperparams: forwarded to the torchrl estimator (``gamma``, ``lmbda``, ...); ``gamma``
                defaults to 0.95 (the paper's Table tab_para), ``lmbda`` to torchrl's default.

        Returns:
            self.

        Examples:
            >>> loss.make_value_estimator("TDLambda", gamma=0.95, lmbda=0.9)  # doctest: +SKIP
            >>> loss.value_estimator.value_estimate(sample, next_value={g: q_next[g] for g in loss.groups})  # doctest: +SKIP
        """
        value_type = _value_type(self.default_value_estimator if value_type is None else value_type)
        cls = VALUE_TYPES.get(value_type, f"{value_type.name} is not one of torchrl's TD estimators")
        if isinstance(cls, str):
            supported = ", ".join(m.name for m in self.SUPPORTED_VALUE_ESTIMATORS)
            raise ValueError(f"value_type {value_type.name} is not supported by {type(self).__name__}: {cls}. "
                             f"Supported: {supported}")
        hp = {"gamma": DEFAULT_GAMMA}
        if value_type is ValueEstimators.TDLambda:
            hp["lmbda"] = default_value_kwargs(value_type)["lmbda"]
        hp.update(hyperparams)
        hp.pop("value_network", None)
        self.value_type = value_type
        estimators = {}
        for g in self.groups:
            est = cls(value_network=None, **hp)
            est.set_keys(**self._estimator_keys(g))
            estimators[g] = est
        self._value_estimator = GroupValueEstimator(estimators, value_type)
        return self

    @property
    def gamma(self) -> float:
        return self.value_estimator.gamma

    # ------------------------------------------------------------------ functional calls
    def _params_context(self, params: TensorDictParams):
        """A context that runs the live modules with ``params``, or None if ``params`` is not the live set.

        The modules already hold the live parameters (``convert_to_functional`` wraps the very same
        ``nn.Parameter`` objects), so the live set needs no swap, and a detached live set (torchrl's
        ``_cached_detached_*``) is the live one with ``requires_grad`` off for the call: a swap
        with ``to_module`` costs more than the forward of networks as small as the paper's.
        """
        for name, detached in self._DETACHED_CACHE.items():
            live = self._modules.get(name + "_params")  # registered TensorDictParams
            if live is None:
                continue
            if params is live:
                return contextlib.nullcontext()
            if detached is not None and params is getattr(self, detached):
                return _frozen(getattr(self, name))
        return None

    def _build_target_modules(self) -> None:
        """Copies of the modules that HOLD the target parameters, one per target set.

        Calling a copy runs the target networks without swapping the target parameters in and out
        with ``to_module`` around every call. Its tensors are the target set's own leaves, so
        SoftUpdate's and ``load_state_dict``'s in-place writes reach it; a conversion of the loss
        (``.to()``, ``.double()``), which replaces the leaves, rebuilds it (:meth:`_apply`). The copies
        are taken when the loss is built: a hook registered on a module afterwards is not on them.
        They are a plain dict attribute, so neither submodules nor part of the state dict.
        """
        copies = {}
        for name in self._DETACHED_CACHE:
            target = self._modules.get(f"target_{name}_params")
            if target is None:
                continue
            modules = copy.deepcopy(getattr(self, name))
            target.to_module(modules, return_swap=False)
            copies[name] = modules
        self._target_copies = copies

    def _apply(self, fn):
        out = super()._apply(fn)
        self._build_target_modules()
        return out

    def _resolve(self, modules: nn.ModuleDict, params: TensorDictParams):
        """``(modules to call, context)`` that run ``modules`` with ``params``."""
        ctx = self._params_context(params)
        if ctx is not None:
            return modules, ctx
        for name in self._DETACHED_CACHE:
            if params is self._modules.get(f"target_{name}_params"):
                return self._target_copies[name], contextlib.nullcontext()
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
        overrides = {unravel_key(k): v for k, v in overrides.items()} if overrides else {}
        td = TensorDict({}, batch_size=src.batch_size, device=src.device)
        for key in module.in_keys:
            key = unravel_key(key)
            td.set(key, overrides[key] if key in overrides else self._entry(src, key, f"the module of group {g!r}"))
        for key, value in overrides.items():
            td.set(key, value)
        with ctx, set_exploration_type(ExplorationType.DETERMINISTIC):
            return module(td)

    def _actions(
        self,
        params: TensorDictParams,
        src: TensorDictBase,
        overrides: Mapping[str, Mapping[NestedKey, torch.Tensor]] | None = None,
        *,
        activations: dict[str, list[torch.Tensor]] | None = None,
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor | None]]:
        """Every group's action π_g under ``params``, and its pre-squash output (None where the actor
        writes none); ``overrides[g]`` replaces some of group g's actor inputs. A dict passed as
        ``activations`` receives, for the groups whose actor is called directly, the hidden
        activations of its network (for :func:`~torchrl_mgspa.modules.mlp_grad.input_vjp`)."""
        out, action_params = {}, {}
        for g in self.groups:
            ov = overrides.get(g) if overrides is not None else None
            modules, ctx = self._resolve(self.actor_network, params)
            keys = direct_actor_keys(modules[g])
            if keys is not None and unravel_key(keys[1]) == self._gk(g, "action_param") \
                    and unravel_key(keys[2]) == self._gk(g, "action"):
                # make_actors' layout: the network and the squash called directly. The tensordict
                # module path (a new TensorDict, dispatch, TensorDict.from_any on every output) does
                # as much work as a small network's forward; the values are the same tensors
                # (tests/test_direct_paths.py checks it against the module path).
                key = unravel_key(keys[0])
                given = {unravel_key(k): v for k, v in ov.items()} if ov else {}
                x = given[key] if key in given else self._entry(src, key, f"the actor of group {g!r}")
                with ctx:
                    kept = None if activations is None else activations.setdefault(g, [])
                    out[g], action_params[g] = direct_actor_call(modules[g], x, activations=kept)
                continue
            td = self._run(self.actor_network, params, g, src, ov)
            out[g] = td.get(self._gk(g, "action"))
            action_params[g] = td.get(self._gk(g, "action_param"), None)
        return out, action_params

    def _actor_penalty(self, action_params: Mapping[str, torch.Tensor | None], nb: int) -> torch.Tensor | float:
        """openai/maddpg's actor regulariser, ``actor_reg · Σ_i mean(pre-squash output_i²)``, on the
        pre-squash outputs ``action_params`` of :meth:`_actions`.

        Without it the deterministic actors drive their tanh into saturation within a few update
        rounds (lr 0.01, 20 iteration steps per minibatch), after which the actions no longer depend
        on the observation and no state perturbation can matter.
        """
        if self.actor_reg == 0:
            return 0.0
        total = 0.0
        for g, param in action_params.items():
            if param is None:
                raise ValueError(
                    f"actor_reg={self.actor_reg} needs the actor of group {g!r} to write "
                    f"{self._gk(g, 'action_param')} (its pre-squash output); pass actor_reg=0 otherwise"
                )
            per_agent = param.pow(2).mean(-1)  # (*B, n)
            total = total + self._reduce_per_agent(per_agent, nb)
        return self.actor_reg * total

    def _q(self, params: TensorDictParams, g: str, src: TensorDictBase, overrides: Mapping[NestedKey, torch.Tensor]) -> torch.Tensor:
        """q_g with ``params``: critic inputs from ``overrides`` (shared or per-row), else from ``src``.

        Inside :meth:`frozen_critic` on ``src``, the live critic reuses the round's first-layer
        products: with the buffer's joint vector when every override is an :class:`OwnSlot`, else
        with the states when none of them is overridden.
        """
        modules, ctx = self._resolve(self.value_network, params)
        critic = modules[g]
        reuse = self._in_frozen_round(src, params) and isinstance(critic, CentralisedCritic)
        overrides = {unravel_key(k): v for k, v in overrides.items()}
        slots = {k: v for k, v in overrides.items() if isinstance(v, OwnSlot)}
        own_slots = reuse and bool(slots) and len(slots) == len(overrides)
        td = TensorDict({}, batch_size=src.batch_size, device=src.device)
        for key in critic.in_keys:
            key = unravel_key(key)
            value = overrides[key] if key in overrides else self._entry(src, key, f"the critic of group {g!r}")
            if isinstance(value, OwnSlot):
                value = value.base if own_slots else value.rows()
            td.set(key, value)
        with ctx:
            if own_slots:
                joint = self._round_product(src, params, (g, "joint"), lambda: critic.joint_features(td))
                critic.forward_with_own_slots(td, joint, {k: v.own - v.base for k, v in slots.items()})
            elif reuse and 0 < critic.static_dim < critic.joint_dim and \
                    not any(unravel_key(k) in overrides for k in critic.static_keys):
                static = self._round_product(src, params, (g, "static"), lambda: critic.static_features(td))
                critic.forward_with_static(td, static)
            else:
                critic(td)
        return td.get(self._gk(g, "state_action_value"))

    # ------------------------------------------------------------------ the critics' products within a round
    @contextlib.contextmanager
    def frozen_critic(self, batch: TensorDictBase) -> Iterator[None]:
        """Within it, the actor (and state-adversary) losses on ``batch`` reuse the critics' first-layer
        products with the parts of their input that the update round does not change.

        After the critic step of a round the critics are fixed for its actor (and state-adversary)
        steps, all on the same minibatch, so the first layer's products with the minibatch's
        entries are the same in every step: the product with the states and, where a loss replaces
        only agent i's own action (and perturbation) in row i, the product with the buffer's joint
        vector (each step adds the product of its own slots' change). Inside the context they are
        made at their first use and reused; each step multiplies only the columns that change. The values equal the plain computation's
        to float32 rounding (the first layer's sums are grouped differently). Outside the context,
        or on another tensordict than ``batch``, the plain computation runs.

        The critics must not change while it is open (no critic step, no ``load_state_dict``): the
        products would then be stale. The Trainer opens it after each round's critic step.

        Examples:
            >>> value, _ = loss.loss_value(batch)  # doctest: +SKIP
            >>> with loss.frozen_critic(batch):  # doctest: +SKIP
            ...     for _ in range(iterations):
            ...         actor, _ = loss.loss_actor(batch)
        """
        if self._frozen is not None:
            raise RuntimeError("frozen_critic is already open on this loss")
        self._frozen = _FrozenRound(batch)
        try:
            yield
        finally:
            self._frozen = None

    def _in_frozen_round(self, src: TensorDictBase, params: TensorDictParams) -> bool:
        """Whether a critic call on ``src`` with ``params`` is one of the open round's (the live critic, detached)."""
        return self._frozen is not None and src is self._frozen.batch and params is self._cached_detached_value_params

    def _round_product(self, src: TensorDictBase, params: TensorDictParams, key: tuple, compute) -> torch.Tensor:
        """``compute()``, a first-layer product of a critic on ``src`` (no grad); in the open round, made once."""
        if not self._in_frozen_round(src, params):
            with torch.no_grad():
                return compute()
        products = self._frozen.products
        if key not in products:
            with torch.no_grad():
                products[key] = compute()
        return products[key]

    def _done_flags(self, tensordict: TensorDictBase, next_values: Mapping[str, torch.Tensor]) -> TensorDict:
        """Every group's ``("next", reward/done/terminated key)`` for the value estimator; a group
        without done flags gets the root ones (VMAS writes them there), expanded to its shape."""
        nxt = tensordict.get("next")
        out = TensorDict({}, batch_size=tensordict.batch_size, device=tensordict.device)
        for g, like in next_values.items():
            reward = self._gk(g, "reward")
            out.set(("next", *reward), self._entry(nxt, reward, "the value target"))
            for name in ("done", "terminated"):
                key = self._gk(g, name)
                flag = nxt.get(key, None)
                if flag is None:
                    leaf = getattr(self.tensor_keys, name)
                    root = nxt.get(leaf, None)
                    if root is None:
                        raise MissingEntryError(  # (value_targets puts the "next" in front of the key)
                            key, "the value target",
                            f"nor has it the root flag ('next', {leaf!r}) that stands for every group's; "
                            f"{missing_entry_hint(key)}")
                    flag = root.unsqueeze(-2).expand(like.shape) if root.ndim == like.ndim - 1 else root.expand(like.shape)
                out.set(("next", *key), flag)
        return out

    def _reduce_per_agent(self, x: torch.Tensor, batch_dims: int) -> torch.Tensor:
        """SUM over agents (every dimension after the batch's): agent i's network gets exactly the
        gradient of its own loss; then ``reduction`` over the batch (mean, sum, or none: shape ``(*B,)``)."""
        if self.reduction == "none":
            return x.sum(dim=tuple(range(batch_dims, x.ndim))) if x.ndim > batch_dims else x
        if not batch_dims:
            return x.sum()
        batch = tuple(range(batch_dims))
        return (x.mean(dim=batch) if self.reduction == "mean" else x.sum(dim=batch)).sum()

    def _critic_loss_terms(self, pred: torch.Tensor, target: torch.Tensor, batch_dims: int) -> torch.Tensor:
        return self._reduce_per_agent(distance_loss(pred, target.detach(), loss_function=self.loss_function), batch_dims)

    # ------------------------------------------------------------------ critic loss (all three losses)
    def _next_joint_inputs(self, nxt: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        """Joint critic inputs at s' from the target policies (MADDPG: every group's π'_g(o'_g))."""
        actions, _ = self._actions(self.target_actor_network_params, nxt)
        return {self._gk(h, "action"): a for h, a in actions.items()}

    def _target_inputs(
        self, g: str, nxt: TensorDictBase, joint: dict[NestedKey, torch.Tensor]
    ) -> dict[NestedKey, torch.Tensor]:
        """Critic-g inputs of the target value; M3DDPG moves the other agents' actions here."""
        return joint

    def _next_value(
        self, g: str, nxt: TensorDictBase, joint: dict[NestedKey, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, int]]:
        """q'_g at s' (no grad) given the target policies' joint inputs, and counts for the metadata
        (none here; M3DDPG evaluates its attack here and counts its closed-form samples)."""
        return self._q(self.target_value_network_params, g, nxt, self._target_inputs(g, nxt, joint)), {}

    def _value_targets(self, tensordict: TensorDictBase) -> tuple[dict[str, torch.Tensor], dict[str, int]]:
        """:meth:`value_targets` and the counts of the next-value evaluations (summed over groups)."""
        self._check_layout()
        if self.value_type in (ValueEstimators.TD1, ValueEstimators.TDLambda) and tensordict.batch_dims < 2:
            raise ValueError(
                f"value_type {self.value_type.name} reads the sample's last batch dimension as time, and this sample "
                f"has batch_size {list(tensordict.batch_size)}: give samples shaped (batch, time) with consecutive "
                f"steps along time (e.g. a SliceSampler sample reshaped to (num_slices, slice_len)), or use TD0")
        nxt = self._entry(tensordict, "next", "the value target")
        counts: dict[str, int] = {}
        try:
            with torch.no_grad():
                joint = self._next_joint_inputs(nxt)
                next_values = {}
                for g in self.groups:
                    next_values[g], info = self._next_value(g, nxt, joint)
                    for name, n in info.items():
                        counts[name] = counts.get(name, 0) + n
                flags = self._done_flags(tensordict, next_values)
        except MissingEntryError as err:  # every entry above is read under "next"
            raise err.under_next() from None
        with torch.no_grad():
            return self.value_estimator.value_estimate(flags, next_value=next_values), counts

    def value_targets(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """Value targets per group, shape ``(*B, n_g, 1)``, no grad; TD(0) (the default):
        y_g = r_g + γ (1 − terminated_g) q'_g(s', ...).

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            ``dict[group, Tensor]``.
        """
        return self._value_targets(tensordict)[0]

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Critic loss Σ_g Σ_i ℓ(q_i(s, a[, b]), y_i), reduced over the batch, with the buffer's a (and b).

        Also writes the per-sample priority max_{g, i} |q_i − y_i| into ``tensordict`` under
        ``tensor_keys.priority`` (shape ``batch_size``, detached), for torchrl's prioritized replay.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            ``(loss, metadata)``; the metadata (``pred_value``, ``target_value`` and ``td_error``, the
            mean squared TD error, overall and per group) is detached.
        """
        targets, counts = self._value_targets(tensordict)
        nb = tensordict.batch_dims
        total = 0.0
        meta: dict = {}
        preds, tgts, errs, worst = [], [], [], []
        for g in self.groups:
            pred = self._q(self.value_network_params, g, tensordict, {})
            total = total + self._critic_loss_terms(pred, targets[g], nb)
            with torch.no_grad():
                delta = pred.detach() - targets[g]
                err = delta.pow(2)
                meta[g] = {"pred_value": pred.detach().mean(), "target_value": targets[g].mean(), "td_error": err.mean()}
                preds.append(pred.detach().reshape(-1))
                tgts.append(targets[g].reshape(-1))
                errs.append(err.reshape(-1))
                worst.append(delta.abs().flatten(nb).amax(-1))  # (*B,): the group's worst-fitted agent
        meta["pred_value"] = torch.cat(preds).mean()
        meta["target_value"] = torch.cat(tgts).mean()
        meta["td_error"] = torch.cat(errs).mean()
        meta.update(counts)
        priority = torch.stack(worst, -1).amax(-1)
        tensordict.set(self.tensor_keys.priority, priority if tensordict.device is None else priority.to(tensordict.device))
        return total, meta

    @property
    @_cache_values
    def _cached_detached_value_params(self):
        return self.value_network_params.detach()

    @property
    @_cache_values
    def _cached_detached_actor_params(self):
        return self.actor_network_params.detach()
