"""StatePerturbation: the MG-SPA observation channel s -> s̃ = f(s, b) as a torchrl Transform.

For every configured group ``g`` it moves the env's observation to ``(g, "true_observation")``,
obtains b from a :class:`~torchrl_mgspa.modules.StateAdversary` (the paper's state adversary ĩ, not
MPE's ``"adversary"`` group) or from a fixed test-time attack, writes s̃ to ``(g, "observation")``
(where unchanged torchrl policies read it) and keeps b in ``(g, "perturbation")``. A replay buffer
filled by a collector on the transformed env therefore holds (s, b, s̃, a, r, s') per group.
"""

from __future__ import annotations

from collections.abc import Mapping
import functools
import io
import operator
import pickle
from collections.abc import Callable
from multiprocessing.reduction import ForkingPickler
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.data.utils import CloudpickleWrapper
from torchrl.envs.transforms import Transform

from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.perturbations import (
    PerturbationSet,
    fixed_gaussian,
    gaussian,
    laplace,
    linear,
    uniform,
    validate_sigma,
)

__all__ = ["ATTACKS", "FORMATS", "SharedAdversaryEnvFactory", "StatePerturbation", "share_adversaries"]

#: Training-time perturbation formats (used with ``attack="adversary"``): f1 and f2.
FORMATS = ("linear", "gaussian")
#: Where b (or the noise) comes from. ``"random"`` is an alias of ``"fixed-gaussian"`` (f5).
ATTACKS = ("adversary", "none", "random", "fixed-gaussian", "uniform", "laplace", "gaussian")
_NEEDS_ADVERSARY = ("adversary", "gaussian")
_MAY_USE_ADVERSARY = ("adversary", "gaussian", "laplace")


class StatePerturbation(Transform):
    """Perturbs each configured group's observation: s̃ = f(s, b), keeping s and b in the tensordict.

    Attacks (``attack=``):

    - ``"adversary"`` (training and "optimally perturbed" evaluation): b from the group's
      :class:`StateAdversary`; s̃ = f1(s, b) = s + b (``format="linear"``) or
      f2(s, b) = s + N(b, σ²I) (``format="gaussian"``).
    - ``"gaussian"``: s + N(b, σ²I) around an adversary's b (the paper's f3 when that adversary is a
      non-optimal snapshot; the evaluation layer picks the snapshot).
    - ``"none"``: b = 0.
    - ``"random"`` / ``"fixed-gaussian"`` (f5): s + N(0, σ²I), the paper's "randomly perturbed" env at σ = 1.
    - ``"uniform"`` (f4): s + U(−ε, ε) per feature.
    - ``"laplace"`` (f6): s + Laplace(b, laplace_scale), b from the adversary if given, else 0.

    ``(g, "perturbation")`` holds the adversary's b where there is one (before f's noise), otherwise
    s̃ − s. Only f1 and f4 keep s̃ within ε of s; f2, f3, f5, f6 add unbounded noise, as in the paper.
    Noise of the formats and attacks (and the adversaries' exploration noise) is drawn from this
    transform's own ``torch.Generator``: same seed, same noise. Whether the adversary explores follows
    torchrl's exploration type (off under ``set_exploration_type(ExplorationType.DETERMINISTIC)``);
    f2..f6 noise is part of the environment and is always on.

    Multi-process collectors only sync the policy: build the workers' envs with
    :class:`SharedAdversaryEnvFactory` so that in-place optimiser updates of the adversaries are seen
    by the workers' env copies (see docs/perturbation.md).

    Args:
        psets: ``{group: PerturbationSet}``; defaults to each adversary's ``pset``. Required for attacks
            without an adversary (their ε and feature mask come from it).

    Keyword Args:
        adversaries: ``{group: StateAdversary}``.
        attack: one of :data:`ATTACKS` (default ``"adversary"``).
        format: one of :data:`FORMATS`, used by ``attack="adversary"`` (default ``"linear"``).
        sigma: σ of f2/f3/f5 (default 1.0).
        laplace_scale: scale of f6 (default 1.0).
        seed: seed of the transform's generator (default: drawn from torch's global RNG).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> pset = PerturbationSet(0.5)
        >>> adv = StateAdversary(pset, group="agent", n_agents=3, obs_dim=18)
        >>> env = TransformedEnv(base_env, StatePerturbation(adversaries={"agent": adv}))  # doctest: +SKIP
        >>> td = env.reset()  # doctest: +SKIP
        >>> (td["agent", "observation"] - td["agent", "true_observation"]).abs().max() <= 0.5  # doctest: +SKIP
    """

    def __init__(
        self,
        psets: Mapping[str, PerturbationSet] | None = None,
        *,
        adversaries: Mapping[str, StateAdversary] | None = None,
        attack: str = "adversary",
        format: str = "linear",
        sigma: float = 1.0,
        laplace_scale: float = 1.0,
        seed: int | None = None,
    ) -> None:
        if attack not in ATTACKS:
            raise ValueError(f"attack must be one of {ATTACKS}, got {attack!r}")
        if format not in FORMATS:
            raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
        if format != "linear" and attack != "adversary":
            raise ValueError(
                f"format={format!r} only applies to attack='adversary'; attack={attack!r} defines its own noise"
            )
        sigma = validate_sigma(sigma, name="sigma")
        laplace_scale = validate_sigma(laplace_scale, name="laplace_scale")
        if attack == "laplace" and laplace_scale == 0:
            raise ValueError("laplace_scale must be > 0 for attack='laplace'")
        if psets is not None and not hasattr(psets, "items"):  # a dict, a Mapping, an nn.ModuleDict
            raise ValueError(
                f"psets must map each group to its PerturbationSet, e.g. psets={{'agent': pset}}; got a "
                f"{type(psets).__name__}")
        if adversaries is not None and not hasattr(adversaries, "items"):  # a dict, a Mapping, an nn.ModuleDict
            raise ValueError(
                f"adversaries must map each group to its StateAdversary, e.g. adversaries={{'agent': adv}}; got a "
                f"{type(adversaries).__name__}")
        adversaries = dict(adversaries or {})
        psets = dict(psets or {})
        for g, adv in adversaries.items():
            if not isinstance(adv, StateAdversary):
                raise ValueError(f"adversaries[{g!r}] must be a StateAdversary, got {type(adv).__name__}")
            if adv.group != g:
                raise ValueError(f"adversaries[{g!r}] was built for group {adv.group!r}")
        for g, pset in psets.items():
            if not isinstance(pset, PerturbationSet):
                raise ValueError(f"psets[{g!r}] must be a PerturbationSet, got {type(pset).__name__}")
            if g in adversaries and pset is not adversaries[g].pset:
                raise ValueError(
                    f"psets[{g!r}] is not adversaries[{g!r}].pset; give the set once (to the adversary)"
                )
        if attack in _NEEDS_ADVERSARY:
            if not adversaries:
                raise ValueError(f"attack={attack!r} needs adversaries={{group: StateAdversary}}")
            missing = sorted(set(psets) - set(adversaries))
            if missing:
                raise ValueError(f"attack={attack!r}: groups {missing} are in psets but have no adversary")
        elif attack not in _MAY_USE_ADVERSARY and adversaries:
            raise ValueError(f"attack={attack!r} does not use adversaries; pass adversaries=None")
        for g, adv in adversaries.items():
            psets.setdefault(g, adv.pset)
        if not psets:
            raise ValueError(f"attack={attack!r} needs psets={{group: PerturbationSet}} to know which groups to perturb")
        if attack == "laplace" and adversaries and set(adversaries) != set(psets):
            raise ValueError(
                f"attack='laplace' with adversaries needs one for every group in psets: {sorted(psets)}"
            )

        self.groups = sorted(psets)
        super().__init__(
            in_keys=[(g, "observation") for g in self.groups],
            out_keys=[(g, k) for g in self.groups for k in ("observation", "true_observation", "perturbation")],
        )
        self.attack = attack
        self.format = format
        self.sigma = sigma
        self.laplace_scale = laplace_scale
        self.psets = nn.ModuleDict(psets)
        self.adversaries = nn.ModuleDict(adversaries)
        self._generator = torch.Generator()
        self._device_generators: dict[str, torch.Generator] = {}
        self.set_seed(seed)

    # ------------------------------------------------------------------ seeding
    def set_seed(self, seed: int | None = None) -> int:
        """Seeds the transform's noise generator; returns the seed used (drawn from torch's RNG if None)."""
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()).item())
        try:
            if isinstance(seed, bool):
                raise TypeError
            seed = operator.index(seed)  # ints and numpy integers, not floats
        except TypeError:
            raise ValueError(f"seed must be an int or None, got {seed!r}") from None
        self._seed = seed
        self._generator.manual_seed(seed)
        self._device_generators.clear()
        return seed

    def _gen(self, device: torch.device) -> torch.Generator:
        if device.type == "cpu":
            return self._generator
        key = str(device)
        if key not in self._device_generators:
            self._device_generators[key] = torch.Generator(device=device).manual_seed(self._seed)
        return self._device_generators[key]

    # ------------------------------------------------------------------ the perturbation itself
    def perturb(self, group: str, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(s̃, b) for the true observations ``s`` of ``group``; differentiable in the adversary's parameters.

        ``b`` is the adversary's action where there is one, otherwise s̃ − s.
        """
        if group not in self.psets:
            raise ValueError(f"group {group!r} is not perturbed by this transform; its groups are {self.groups}")
        pset = self.psets[group]
        pset.check_obs(s, name=f"({group!r}, 'observation')")
        mask = pset.mask
        gen = self._gen(s.device)
        adv = self.adversaries[group] if group in self.adversaries else None
        b = adv.perturbation(s, generator=gen) if adv is not None else None
        attack = self.attack
        if attack == "adversary":
            if self.format == "linear":
                return linear(s, b, mask=mask), b
            return gaussian(s, b, sigma=self.sigma, mask=mask, generator=gen), b
        if attack == "gaussian":
            return gaussian(s, b, sigma=self.sigma, mask=mask, generator=gen), b
        if attack == "laplace":
            b0 = b if b is not None else torch.zeros_like(s)
            s_tilde = laplace(s, b0, scale=self.laplace_scale, mask=mask, generator=gen)
            return s_tilde, (b if b is not None else s_tilde - s)
        if attack == "none":
            return s.clone(), torch.zeros_like(s)
        if attack == "uniform":
            s_tilde = uniform(s, pset.epsilon, mask=mask, generator=gen)
        else:  # "random" / "fixed-gaussian"
            s_tilde = fixed_gaussian(s, sigma=self.sigma, mask=mask, generator=gen)
        return s_tilde, s_tilde - s

    def _apply_groups(self, td: TensorDictBase, *, from_true: bool) -> TensorDictBase:
        for g in self.groups:
            s = td.get((g, "true_observation"), None) if from_true else None
            if s is None:
                s = td.get((g, "observation"), None)
            if s is None:
                if self.missing_tolerance:
                    continue
                raise ValueError(
                    f"unknown group {g!r} in StatePerturbation: no ({g!r}, 'observation') in the tensordict; "
                    f"the env's groups are {sorted(k for k in td.keys() if isinstance(td.get(k), TensorDictBase))}"
                )
            s_tilde, b = self.perturb(g, s)
            td.set((g, "true_observation"), s)
            td.set((g, "perturbation"), b)
            td.set((g, "observation"), s_tilde)
        return td

    def _validate_against_parent(self) -> None:
        # Once per parent: the env's groups and sizes against the sets/adversaries, with readable errors
        # (reset may run before anything asks for the transformed spec).
        parent = self.parent
        if parent is None or self.__dict__.get("_validated_parent") is parent:
            return
        spec = parent.full_observation_spec
        available = sorted(k for k in spec.keys() if isinstance(spec[k], Composite) and "observation" in spec[k].keys())
        for g in self.groups:
            self._check_group_spec(g, spec[g, "observation"] if g in available else None, available)
        self.__dict__["_validated_parent"] = parent

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._validate_against_parent()
        # Inside the env, b is data: no graph. Losses recompute b from the stored true observation.
        with torch.no_grad():
            return self._apply_groups(next_tensordict, from_true=False)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # torchrl's default _reset leaves the reset observation untouched (ObservationNorm overrides it too).
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use (losses, replay-buffer samples): recomputes b and s̃ from ``(g, "true_observation")``
        (or ``(g, "observation")`` if there is none) with gradients enabled."""
        return self._apply_groups(tensordict, from_true=True)

    # ------------------------------------------------------------------ specs
    def _check_group_spec(self, g: str, obs_spec: Any, available: list[str]) -> tuple[int, int]:
        if g not in available:
            raise ValueError(f"unknown group {g!r} in StatePerturbation; the env's groups are {available}")
        shape = obs_spec.shape
        if len(shape) < 2:
            raise ValueError(f"group {g!r}: observation spec shape {tuple(shape)} has no (n_agents, obs_dim) dims")
        n, d = int(shape[-2]), int(shape[-1])
        pset = self.psets[g]
        if pset.obs_dim is not None and pset.obs_dim != d:
            raise ValueError(f"group {g!r}: the env's observation has obs_dim={d}, psets[{g!r}] expects {pset.obs_dim}")
        n_expected = pset.n_agents if pset.n_agents is not None else (
            pset.epsilon.numel() if pset.epsilon.ndim == 1 else None
        )
        if n_expected is not None and n_expected != n:
            raise ValueError(f"group {g!r}: the env has n_agents={n}, psets[{g!r}] expects {n_expected}")
        if pset.mask is not None and pset.mask.shape[-1] != d:
            raise ValueError(f"group {g!r}: mask has {pset.mask.shape[-1]} features, the observation has obs_dim={d}")
        if g in self.adversaries:
            adv = self.adversaries[g]
            if (adv.n_agents, adv.obs_dim) != (n, d):
                raise ValueError(
                    f"group {g!r}: the env's observation is (n_agents={n}, obs_dim={d}) but the state adversary "
                    f"expects (n_agents={adv.n_agents}, obs_dim={adv.obs_dim})"
                )
        return n, d

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        available = sorted(
            k for k in observation_spec.keys() if isinstance(observation_spec[k], Composite)
            and "observation" in observation_spec[k].keys()
        )
        for g in self.groups:
            spec = observation_spec[g, "observation"] if g in available else None
            self._check_group_spec(g, spec, available)
            observation_spec[g, "true_observation"] = spec.clone()
            # s̃ and b are unbounded: f2, f3, f5, f6 add Gaussian/Laplace noise of unbounded support.
            unbounded = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
            observation_spec[g, "perturbation"] = unbounded.clone()
            observation_spec[g, "observation"] = unbounded
        return observation_spec

    def extra_repr(self) -> str:
        extra = f"groups={self.groups}, attack={self.attack!r}"
        if self.attack == "adversary":
            extra += f", format={self.format!r}"
        if self.attack in ("gaussian", "random", "fixed-gaussian") or self.format == "gaussian":
            extra += f", sigma={self.sigma}"
        if self.attack == "laplace":
            extra += f", laplace_scale={self.laplace_scale}"
        return extra


def share_adversaries(module: nn.Module) -> nn.Module:
    """Puts ``module``'s parameters and buffers (a StateAdversary, a dict of them, or a StatePerturbation)
    in shared memory and returns it.

    Call it BEFORE building a multi-process collector whose env factory closes over the adversaries:
    torchrl syncs only the policy's weights to the workers, but a worker's env then holds views of the
    same shared storages, so every in-place update in the main process (optimiser steps, ``copy_``,
    ``zero_``, annealing ``exploration_sigma``) is visible there without a copy. Replacing a parameter
    object (``module.weight = nn.Parameter(...)``, ``load_state_dict(..., assign=True)``) breaks the link.
    """
    if isinstance(module, Mapping):
        for m in module.values():
            share_adversaries(m)
        return module
    if not isinstance(module, nn.Module):
        raise ValueError(f"module must be an nn.Module or a mapping of them, got {type(module).__name__}")
    module.share_memory()
    not_shared = [n for n, t in [*module.named_parameters(), *module.named_buffers()] if not t.is_shared()]
    if not_shared:
        raise RuntimeError(f"could not place {not_shared} in shared memory")
    return module


def _forking_dumps(obj: Any) -> bytes:
    buf = io.BytesIO()
    ForkingPickler(buf, pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


def _rebuild_factory(create_env_fn: CloudpickleWrapper, adversaries_bytes: bytes) -> SharedAdversaryEnvFactory:
    factory = SharedAdversaryEnvFactory.__new__(SharedAdversaryEnvFactory)
    factory._create_env_fn = create_env_fn
    factory.adversaries = pickle.loads(adversaries_bytes)
    return factory


class SharedAdversaryEnvFactory:
    """Env factory for multi-process collectors whose envs hold state adversaries updated by training.

    torchrl's collectors sync only the POLICY to their workers. The adversaries live in the env's
    :class:`StatePerturbation`, so this factory (1) puts them in shared memory and (2) ships them to each
    worker as shared-memory handles: ``create_env_fn(adversaries=..., **kwargs)`` then builds the worker's
    env around views of the same storages, and every in-place update made in the main process
    (optimiser steps, ``copy_``, ``zero_``, annealing ``exploration_sigma``) is seen by the workers at
    their next step, without any call to the collector.

    Why a class and not a closure: torchrl cloudpickles env factories (``CloudpickleWrapper``), and
    cloudpickle copies tensors by value, so a closure over the adversaries gives each worker a frozen
    copy (checked with torchrl 0.14.1's ``MultiSyncCollector``, spawn start method). This factory's
    ``__reduce__`` pickles the adversaries with multiprocessing's ``ForkingPickler``, where torch
    registers its shared-memory reductions; under the fork start method the inherited objects are
    shared already.

    The link breaks if a parameter OBJECT is replaced (``module.weight = nn.Parameter(...)``,
    ``load_state_dict(..., assign=True)``); use ``load_state_dict`` (copies in place) or ``copy_``.
    Workers may read weights halfway through an optimiser step (as in Hogwild); the update is at most
    one step stale.

    Args:
        create_env_fn: ``create_env_fn(adversaries=..., **kwargs) -> EnvBase``; may be a lambda or closure.
        adversaries: a StateAdversary, a ``{group: StateAdversary}`` dict, or any nn.Module to share.

    Keyword Args:
        **kwargs: extra keyword arguments for ``create_env_fn`` (picklable).

    Examples:
        >>> advs = make_state_adversaries(make_base_env(), 0.5)  # doctest: +SKIP
        >>> def make_env(adversaries):  # doctest: +SKIP
        ...     return TransformedEnv(make_base_env(), StatePerturbation(adversaries=adversaries))
        >>> factory = SharedAdversaryEnvFactory(make_env, advs)  # doctest: +SKIP
        >>> collector = MultiSyncCollector([factory] * 2, policy, frames_per_batch=100)  # doctest: +SKIP
    """

    def __init__(self, create_env_fn: Callable[..., Any], adversaries: Any, **kwargs: Any) -> None:
        if not callable(create_env_fn):
            raise ValueError(f"create_env_fn must be callable, got {type(create_env_fn).__name__}")
        if isinstance(adversaries, Mapping):
            adversaries = dict(adversaries)
        # CloudpickleWrapper (torchrl's) lets create_env_fn be a lambda or closure; the extra kwargs ride with it.
        self._create_env_fn = CloudpickleWrapper(functools.partial(create_env_fn, **kwargs))
        self.adversaries = share_adversaries(adversaries)

    def __call__(self, **kwargs: Any) -> Any:
        return self._create_env_fn(adversaries=self.adversaries, **kwargs)

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[CloudpickleWrapper, bytes]]:
        return (_rebuild_factory, (self._create_env_fn, _forking_dumps(self.adversaries)))
