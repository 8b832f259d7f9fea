"""The paper's STATE adversary ĩ: a tensordict module that perturbs what agent i observes.

Not to be confused with MPE's ``"adversary"`` group (predators, the deceiving team): that is an
ordinary group of agents. Every MPE agent of every group, the ``"adversary"`` group included, gets
its own state adversary here. The state adversary reads the TRUE observation
``(group, "true_observation")`` and writes its action b ∈ B(ε) to ``(group, "perturbation")``;
:class:`~torchrl_mgspa.transforms.StatePerturbation` then turns b into the perturbed observation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_mgspa.modules.actors import FusedMultiAgentMLP
from torchrl_mgspa.perturbations import PerturbationSet, validate_sigma

__all__ = ["StateAdversary", "make_state_adversaries"]


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


def _warn_if_frozen_copy(adv: nn.Module) -> None:
    """Warns when a state adversary arrives by value in a worker process (a ParallelEnv or multi-process
    collector worker): its copy never sees the parent's optimiser steps."""
    import multiprocessing
    import warnings

    if multiprocessing.parent_process() is None:
        return
    tensors = [*adv.parameters(), *adv.buffers()]
    if tensors and not all(t.is_shared() for t in tensors):
        warnings.warn(
            f"a StateAdversary of group {getattr(adv, 'group', '?')!r} was copied by value into worker process "
            f"{multiprocessing.current_process().name}: it stays frozen there while the parent trains it. Build "
            "the workers' envs with torchrl_mgspa.transforms.SharedAdversaryEnvFactory to share it (docs/design.md)",
            RuntimeWarning, stacklevel=2)


class StateAdversary(TensorDictModuleBase):
    """State adversary ĩ of every agent of one group (the paper's ρ^ĩ(b | s)), on torchrl's MultiAgentMLP.

    Deterministic mode: ``b = pset.squash(MLP(s))`` which lies in B(ε) and is differentiable in the MLP
    parameters (no clipping, which would zero the gradient once the adversary saturates).
    Exploration (only when torchrl's exploration type is ``RANDOM``, which collectors set by default;
    off under ``set_exploration_type(DETERMINISTIC)`` or any other type):
    ``b = pset.project(b + exploration_sigma · N(0, I))``. Outside any exploration context,
    ``default_exploration_type`` decides (``DETERMINISTIC`` by default, as tensordict's
    ``ProbabilisticTensorDictModule``): a loss calling the adversary on replay data gets the noise-free b
    without having to remember a context manager.
    Stochastic variant (``stochastic=True``): the MLP outputs ``loc`` and ``scale`` and
    ``b = pset.squash(loc + scale · ξ)``, ξ ~ N(0, I) (a reparameterised sample, so gradients flow);
    in a non-random exploration mode ``b = pset.squash(loc)``. ``loc`` and ``scale`` are written to
    ``(group, "perturbation_loc")`` and ``(group, "perturbation_scale")``.

    Args:
        pset: the constraint set B(ε) of this group (its ``n_agents``/``obs_dim`` if set must match).

    Keyword Args:
        group: the group name (e.g. ``"agent"``; ``"adversary"`` is MPE's predator group, an ordinary
            group whose agents get state adversaries like every other).
        n_agents: agents in the group.
        obs_dim: observation size of one agent.
        centralised: if ``True`` each state adversary reads the group's global state (all its agents'
            true observations) instead of its own agent's.
        share_params: one network for all agents of the group (default: one per agent, as in the paper).
        num_cells: hidden layer sizes (default 2×64, the paper's).
        activation_class: hidden activation (default ReLU, the paper's).
        stochastic: reparameterised Gaussian variant (see above).
        exploration_sigma: std of the additive exploration noise (a buffer: it can be annealed in place
            and, once shared, the change reaches collector workers).
        default_exploration_type: the exploration type assumed when none is set (``DETERMINISTIC`` or
            ``RANDOM``).
        in_key / out_key: default ``(group, "true_observation")`` / ``(group, "perturbation")``.
        device: device of the parameters.

    Examples:
        >>> from tensordict import TensorDict
        >>> pset = PerturbationSet(0.5, norm="linf")
        >>> adv = StateAdversary(pset, group="agent", n_agents=3, obs_dim=18)
        >>> td = TensorDict({("agent", "true_observation"): torch.randn(4, 3, 18)}, [4])
        >>> b = adv(td)["agent", "perturbation"]
        >>> bool((b.abs() <= 0.5).all())
        True
    """

    def __init__(
        self,
        pset: PerturbationSet,
        *,
        group: str,
        n_agents: int,
        obs_dim: int,
        centralised: bool = False,
        share_params: bool = False,
        num_cells: Sequence[int] = (64, 64),
        activation_class: type[nn.Module] = nn.ReLU,
        stochastic: bool = False,
        exploration_sigma: float = 0.0,
        default_exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
        in_key: Any = None,
        out_key: Any = None,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(pset, PerturbationSet):
            raise ValueError(f"pset must be a PerturbationSet, got {type(pset).__name__}")
        if not isinstance(group, str) or not group:
            raise ValueError(f"group must be a non-empty string, got {group!r}")
        n_agents = _positive_int(n_agents, "n_agents")
        obs_dim = _positive_int(obs_dim, "obs_dim")
        if pset.n_agents is not None and pset.n_agents != n_agents:
            raise ValueError(f"group {group!r}: pset has n_agents={pset.n_agents} but the adversary n_agents={n_agents}")
        if pset.obs_dim is not None and pset.obs_dim != obs_dim:
            raise ValueError(f"group {group!r}: pset has obs_dim={pset.obs_dim} but the adversary obs_dim={obs_dim}")
        if pset.epsilon.ndim == 1 and pset.epsilon.numel() != n_agents:
            raise ValueError(
                f"group {group!r}: per-agent epsilon has {pset.epsilon.numel()} values, n_agents={n_agents}"
            )
        num_cells = list(num_cells)
        if not num_cells or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in num_cells):
            raise ValueError(f"num_cells must be a non-empty sequence of positive integers, got {num_cells!r}")
        sigma = validate_sigma(exploration_sigma, name="exploration_sigma")
        allowed = (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM)
        if default_exploration_type not in allowed:
            raise ValueError(
                f"default_exploration_type must be one of {[t.name for t in allowed]}, got {default_exploration_type!r}"
            )

        self.group = group
        self.in_keys = [in_key if in_key is not None else (group, "true_observation")]
        out = out_key if out_key is not None else (group, "perturbation")
        self.out_keys = [out]
        if stochastic:
            out_t = out if isinstance(out, tuple) else (out,)
            self.out_keys += [out_t[:-1] + (out_t[-1] + "_loc",), out_t[:-1] + (out_t[-1] + "_scale",)]
        super().__init__()
        self.pset = pset
        self.n_agents = n_agents
        self.obs_dim = obs_dim
        self.centralised = bool(centralised)
        self.share_params = bool(share_params)
        self.stochastic = bool(stochastic)
        self.default_exploration_type = default_exploration_type
        # FusedMultiAgentMLP: MultiAgentMLP's parameters and state dict, batched matmuls instead of vmap.
        self.net = FusedMultiAgentMLP(
            n_agent_inputs=obs_dim,
            n_agent_outputs=2 * obs_dim if stochastic else obs_dim,
            n_agents=n_agents,
            centralized=self.centralised,
            share_params=self.share_params,
            depth=len(num_cells),
            num_cells=num_cells,
            activation_class=activation_class,
            device=device,
        )
        # NormalParamExtractor: tensordict's split into (loc, positive scale), softplus biased so scale(0) = 1.
        self.param_extractor = NormalParamExtractor() if stochastic else None
        self.register_buffer("exploration_sigma", torch.tensor(sigma, device=device))

    def _check(self, s: torch.Tensor) -> None:
        if s.ndim < 2 or s.shape[-1] != self.obs_dim or s.shape[-2] != self.n_agents:
            raise ValueError(
                f"state adversary of group {self.group!r} expects true observations of shape "
                f"(*batch, n_agents={self.n_agents}, obs_dim={self.obs_dim}), got {tuple(s.shape)}"
            )

    def explores(self) -> bool:
        """Whether a call now adds noise (exploration noise; the stochastic variant's sample)."""
        current = exploration_type()
        return (current if current is not None else self.default_exploration_type) is ExplorationType.RANDOM

    def _noise(self, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return torch.randn(like.shape, generator=generator, dtype=like.dtype, device=like.device)

    def _compute(
        self, s: torch.Tensor, generator: torch.Generator | None, *, explore: bool | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(b, loc, scale); ``explore`` None: as the current exploration type says (:meth:`explores`)."""
        self._check(s)
        explore = self.explores() if explore is None else explore
        raw = self.net(s)
        loc = scale = None
        if self.stochastic:
            loc, scale = self.param_extractor(raw)
            raw = loc + scale * self._noise(loc, generator) if explore else loc
        b = self.pset.squash(raw)
        if explore and float(self.exploration_sigma) > 0:
            # The projection is the Euclidean one onto B(ε); no gradient is needed through the noise.
            b = self.pset.project(b + self.exploration_sigma.to(b) * self._noise(b, generator))
        return b, loc, scale

    def deterministic_perturbation(self, s: torch.Tensor) -> torch.Tensor:
        """b for true observations ``s`` without exploration noise: what :meth:`forward` writes under
        ``ExplorationType.DETERMINISTIC`` (the stochastic variant: ``pset.squash(loc)``), whatever the
        current exploration type. The losses call it directly (see ``RMAACLoss._perturbations``)."""
        return self._compute(s, None, explore=False)[0]

    def perturbation(self, s: torch.Tensor, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """b for true observations ``s`` of shape ``(*batch, n_agents, obs_dim)``, honouring the exploration type."""
        return self._compute(s, generator)[0]

    def __getstate__(self) -> dict[str, Any]:
        import os

        state = dict(super().__getstate__())
        state["_pickled_in_pid"] = os.getpid()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        import os

        pid = state.pop("_pickled_in_pid", None)
        super().__setstate__(state)
        if pid is not None and pid != os.getpid():  # not a deepcopy: bytes from another process
            _warn_if_frozen_copy(self)

    def forward(self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None) -> TensorDictBase:
        """Writes b (and, if stochastic, loc and scale) for the true observation in ``tensordict``.

        ``generator`` (optional) draws the exploration / sampling noise, so a seeded caller (the
        transform) gets the same noise for the same seed.
        """
        s = tensordict.get(self.in_keys[0], None)
        if s is None:
            raise ValueError(
                f"state adversary of group {self.group!r} reads {self.in_keys[0]!r}, which the tensordict lacks"
            )
        b, loc, scale = self._compute(s, generator)
        tensordict.set(self.out_keys[0], b)
        if self.stochastic:
            tensordict.set(self.out_keys[1], loc)
            tensordict.set(self.out_keys[2], scale)
        return tensordict

    def get_dist(self, tensordict: TensorDictBase) -> torch.distributions.Normal:
        """The Normal over the PRE-squash value (stochastic variant only), for likelihood-based losses."""
        if not self.stochastic:
            raise ValueError("get_dist needs stochastic=True; a deterministic state adversary has no distribution")
        s = tensordict.get(self.in_keys[0])
        self._check(s)
        loc, scale = self.param_extractor(self.net(s))
        return torch.distributions.Normal(loc, scale)


def _group_sizes(env_or_specs: Any) -> dict[str, tuple[int, int]]:
    spec = getattr(env_or_specs, "observation_spec", env_or_specs)
    sizes = {}
    for group in spec.keys():
        sub = spec[group]
        if not hasattr(sub, "keys"):
            continue
        obs = sub.get("true_observation", None) if "true_observation" in sub.keys() else sub.get("observation", None)
        if obs is None or len(obs.shape) < 2:
            continue
        sizes[group] = (int(obs.shape[-2]), int(obs.shape[-1]))
    return sizes


def make_state_adversaries(
    env_or_specs: Any,
    pset_per_group: Mapping[str, PerturbationSet] | PerturbationSet | float,
    **kwargs: Any,
) -> dict[str, StateAdversary]:
    """One :class:`StateAdversary` per group of an env (or of its observation spec).

    Args:
        env_or_specs: a torchrl env (its ``observation_spec`` is read) or a ``Composite`` observation spec
            with per-group ``"observation"`` entries of shape ``(n_agents, obs_dim)``.
        pset_per_group: ``{group: PerturbationSet}`` (only these groups get adversaries), or one
            PerturbationSet / ε shared by every group.
        **kwargs: passed to every :class:`StateAdversary` (``share_params``, ``stochastic``, ...).

    Examples:
        >>> advs = make_state_adversaries(env, 0.5)  # doctest: +SKIP
    """
    sizes = _group_sizes(env_or_specs)
    if not sizes:
        raise ValueError("env_or_specs has no group with an (n_agents, obs_dim) observation entry")
    if isinstance(pset_per_group, Mapping):
        unknown = sorted(set(pset_per_group) - set(sizes))
        if unknown:
            raise ValueError(f"pset_per_group names unknown groups {unknown}; the env's groups are {sorted(sizes)}")
        psets = dict(pset_per_group)
    else:
        psets = {
            g: pset_per_group if isinstance(pset_per_group, PerturbationSet) else PerturbationSet(pset_per_group)
            for g in sizes
        }
    return {
        g: StateAdversary(pset, group=g, n_agents=sizes[g][0], obs_dim=sizes[g][1], **kwargs)
        for g, pset in psets.items()
    }
