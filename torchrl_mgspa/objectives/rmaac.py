"""RMAAC (He et al., TMLR 2023): robust multi-agent actor-critic with state-perturbation adversaries."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from torchrl_mgspa.modules.actors import FusedMultiAgentMLP, _no_hooks
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.mlp_grad import input_vjp
from torchrl_mgspa.objectives.common import MultiGroupLoss, OwnSlot
from torchrl_mgspa.perturbations import PERTURBATION_FORMATS, gaussian, linear, validate_sigma

__all__ = ["RMAACLoss"]


def _direct_adversary(adv: nn.Module) -> bool:
    """Whether ``adv`` is exactly a :class:`StateAdversary` without hooks (its deterministic b can be
    called directly; anything else runs through its module)."""
    return type(adv) is StateAdversary and _no_hooks(adv) and _no_hooks(adv.net)


def _perturbation_size(b: torch.Tensor) -> torch.Tensor:
    """Batch mean of max_k |b_k| (detached), a diagnostic of the losses' metadata."""
    return b.detach().abs().amax(-1).mean()


class _ReverseGrad(torch.autograd.Function):
    """Identity forward, negated gradient backward (lets one backward serve ascent and descent)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return -grad


class _SubtractGrad(torch.autograd.Function):
    """Identity forward; backward subtracts ``holder["correction"]`` (set after the forward) from the gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, holder: dict) -> torch.Tensor:
        ctx.holder = holder
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        correction = ctx.holder.get("correction")
        return (grad if correction is None else grad - correction), None


class RMAACLoss(MultiGroupLoss):
    """RMAAC with deterministic policies (the paper's Algorithm "RMAAC with deterministic policies").

    Every agent i has a policy π_i(s̃_i) and a state adversary ρ_i(s) (the paper's ĩ; NOT MPE's
    "adversary" group, which is an ordinary group of agents here). The state adversary sees the true
    state, the agent acts on s̃_i = f(s_i, b_i) with f1 ``"linear"`` s + b or f2 ``"gaussian"``
    s + b + σ ξ. Per agent i of every group (sums over agents, means over the batch):

    * critic on the TRUE state, all agents' actions and all state adversaries' actions::

          y_i = r_i + γ (1 − terminated_i) q'_i(s', a', b'),  b' = ρ'(s'),  a' = π'(f(s', b'))
          L_critic = Σ_i mean (q_i(s, a, b) − y_i)²             (a, b from the buffer)

    * actor ASCENT on q_i at a_i = π_i(s̃_i), s̃_i = f(s_i, b_i), b_i = ρ_i(s_i) held fixed::

          L_actor = Σ_i mean −q_i(s, a_1, ..., π_i(f(s_i, ρ_i(s_i))), ..., a_N, b_1, ..., ρ_i(s_i), ..., b_N)

    * state-adversary DESCENT on the same q_i (the adversary receives −r_i)::

          L_adversary = Σ_i mean +q_i(s, ..., π_i(f(s_i, ρ_i(s_i))), ..., ρ_i(s_i), ...)

      whose gradient in ω_i is the paper's [∇_b q + ∇_a q · ∇_s̃ π · ∇_b f] · ∇_ω ρ: autograd follows
      b into q directly and through a = π(f(s, b)) (the "reg" term). ``reg=False`` cuts the path
      through π (the public code's behaviour, for ablation): the gradient is then ∇_b q · ∇_ω ρ.

    **Critics without b (the q(s, a) ablation, benchmark method ``RM1-qsa``).** A critic built with
    ``make_critics(..., with_perturbation=False)`` reads no b; the loss sees that from its in_keys
    (per critic) and then feeds no b into it anywhere: the critic loss is Σ_i mean (q_i(s, a) − y_i)²
    with y_i = r_i + γ (1 − terminated_i) q'_i(s', a'), a' = π'(f(s', ρ'(s'))), and the actor and
    state-adversary losses evaluate q_i(s, ..., π_i(f(s_i, ρ_i(s_i))), ..., a_N). In MPE the true q
    does not depend on b once a is given; without the learned ∂q/∂b (which drives the state
    adversaries to ±ε within a few rounds) their gradient is the reg path alone,
    ∇_a q · ∇_s̃ π · ∇_b f · ∇_ω ρ, still a descent on q_i. ``reg=False`` would leave them no gradient
    and is refused (ValueError on the first call). b is then not among the loss's in_keys, so a replay
    buffer need not store it.

    As in MADDPG, only agent i's own a_i and b_i come from the current policies in q_i; the other
    agents' a_j, b_j are the buffer's. The actor and adversary losses use detached critic
    parameters, the adversary loss detached actor parameters: each loss trains only its own part.
    The state adversaries run with ``ExplorationType.DETERMINISTIC`` inside the loss.

    Args:
        actors: ``dict[group, module]`` reading ``(g, "observation")`` and writing ``(g, "action")``
            (e.g. :func:`~torchrl_mgspa.modules.actors.make_actors`).
        critics: ``dict[group, module]`` reading every group's true observation, ``action`` AND
            ``perturbation`` (``make_critics(..., with_perturbation=True)``, the paper's q(s, a, b)),
            or, for the ablation, no ``perturbation`` at all (``with_perturbation=False``, q(s, a)).
        adversaries: ``dict[group, module]``, any tensordict module reading ``(g, "true_observation")``
            and writing ``(g, "perturbation")`` b ∈ B(ε), differentiable in its parameters (e.g.
            :class:`~torchrl_mgspa.modules.adversary.StateAdversary`). If it has a ``pset``
            attribute, its feature ``mask`` also masks f2's noise.

    Keyword Args:
        perturbation: ``"linear"`` (f1, default) or ``"gaussian"`` (f2).
        sigma: f2's noise std (default 1.0, Σ = I as in the paper); ignored by f1.
        reg: keep the adversary-gradient path through the agent's policy (default ``True``, the paper).
        loss_function: critic distance, ``"l2"`` (default), ``"l1"`` or ``"smooth_l1"``.
        actor_reg: weight of openai/maddpg's actor regulariser Σ_i mean(pre-squash output²)
            (default 1e-3, as there; 0 disables it). Keeps the tanh out of saturation.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch (agents and groups
            are always summed); :meth:`loss_actor_and_adversary` refuses ``"none"``.
        delay_actor: must be True (target actors π'), as for :class:`~torchrl_mgspa.objectives.MADDPGLoss`.
        delay_value: must be True (target critics q'). The state adversaries always have targets ρ'.

    Per-step call pattern (the paper's Algorithm: one critic step, then ``iterations`` steps of the
    actors and the state adversaries, then the soft update of all targets)::

        loss = RMAACLoss(actors, critics, adversaries, perturbation="linear")
        loss.make_value_estimator(gamma=0.95)
        updater = SoftUpdate(loss, tau=0.01)     # actors, critics and state adversaries
        critic_opt = torch.optim.Adam(loss.critic_parameters(), lr=0.01)
        actor_opt = torch.optim.Adam(loss.actor_parameters(), lr=0.01)
        adversary_opt = torch.optim.Adam(loss.adversary_parameters(), lr=0.005)
        batch = replay_buffer.sample()
        lv, _ = loss.loss_value(batch); critic_opt.zero_grad(); lv.backward(); critic_opt.step()
        for _ in range(iterations):
            la, _ = loss.loss_actor(batch); actor_opt.zero_grad(); la.backward(); actor_opt.step()
            lb, _ = loss.loss_adversary(batch); adversary_opt.zero_grad(); lb.backward(); adversary_opt.step()
        updater.step()

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_mgspa.modules.actors import GroupSpec, make_actors
        >>> from torchrl_mgspa.modules.adversary import StateAdversary
        >>> from torchrl_mgspa.modules.critics import make_critics
        >>> from torchrl_mgspa.objectives import RMAACLoss
        >>> from torchrl_mgspa.objectives.synthetic import random_batch
        >>> from torchrl_mgspa.perturbations import PerturbationSet
        >>> specs = {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
        ...          "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}
        >>> state_adversaries = {g: StateAdversary(PerturbationSet(0.5), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim)
        ...                      for g, s in specs.items()}
        >>> loss = RMAACLoss(make_actors(specs), make_critics(specs, with_perturbation=True), state_adversaries)
        >>> out = loss(random_batch(specs, 16))
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_adversary', 'loss_value']
    """

    @dataclass
    class _AcceptedKeys(MultiGroupLoss._AcceptedKeys):
        """Leaf names, the same under every group (see :class:`MultiGroupLoss`).

        Attributes:
            perturbation: the state adversaries' actions b.
            observation_history: the stacked perturbed observations s̃_{t-h+1..t} of history-dependent
                actors (``torchrl_mgspa.transforms.history_transform``), newest frame last.
        """

        perturbation: NestedKey = "perturbation"
        observation_history: NestedKey = "observation_history"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    adversary_network: nn.ModuleDict
    adversary_network_params: TensorDictParams
    target_adversary_network_params: TensorDictParams

    _LOSS_KEYS = ("loss_actor", "loss_adversary", "loss_value")
    _GROUP_DIAGNOSTICS = (*MultiGroupLoss._GROUP_DIAGNOSTICS, "state_adversary_value", "perturbation_size")

    def __init__(
        self,
        actors: Mapping[str, TensorDictModuleBase],
        critics: Mapping[str, TensorDictModuleBase],
        adversaries: Mapping[str, TensorDictModuleBase],
        *,
        perturbation: str = "linear",
        sigma: float = 1.0,
        reg: bool = True,
        loss_function: str = "l2",
        actor_reg: float = 1e-3,
        reduction: str = "mean",
        delay_actor: bool = True,
        delay_value: bool = True,
    ) -> None:
        super().__init__(actors, critics, loss_function=loss_function, actor_reg=actor_reg, reduction=reduction,
                         delay_actor=delay_actor, delay_value=delay_value)
        if not isinstance(adversaries, Mapping) or set(adversaries) != set(self.groups):
            got = sorted(adversaries) if isinstance(adversaries, Mapping) else type(adversaries).__name__
            raise ValueError(
                f"adversaries must give every group {self.groups} a state adversary (the paper's ĩ), got {got}"
            )
        if perturbation not in PERTURBATION_FORMATS:
            raise ValueError(f"perturbation must be one of {tuple(PERTURBATION_FORMATS)}, got {perturbation!r}")
        if not isinstance(reg, bool):
            raise ValueError(f"reg must be True or False, got {reg!r}")
        self.perturbation = perturbation
        self.sigma = validate_sigma(sigma)
        self.reg = reg
        self.convert_to_functional(
            nn.ModuleDict({g: adversaries[g] for g in self.groups}), "adversary_network", create_target_params=True
        )
        self._build_target_modules()  # (now with the state adversaries' targets)

    # ------------------------------------------------------------------ layout
    def critic_reads_perturbation(self) -> dict[str, bool]:
        """``{group: whether its critic reads b}``, from the critics' in_keys: q_i(s, a, b) (the paper,
        ``make_critics(..., with_perturbation=True)``) or q_i(s, a) (the ablation). A critic reading
        any group's b must read every group's (checked on the first call)."""
        b_keys = {self._gk(h, "perturbation") for h in self.groups}
        return {g: any(unravel_key(i) in b_keys for i in self.value_network[g].in_keys) for g in self.groups}

    def _required_critic_inputs(self, g: str) -> list[NestedKey]:
        actions = [self._gk(h, "action") for h in self.groups]
        if not self.critic_reads_perturbation()[g]:
            return actions
        return actions + [self._gk(h, "perturbation") for h in self.groups]

    def _validate_layout(self) -> None:
        super()._validate_layout()
        for g in self.groups:
            if not self.reg and not self.critic_reads_perturbation()[g]:
                raise ValueError(
                    f"reg=False with a critic of group {g!r} that does not read b ({self._gk(g, 'perturbation')}): "
                    f"the state adversaries of {g!r} would get no gradient at all (with a q(s, a) critic their "
                    f"only gradient is the path through the agent's policy, which reg=False cuts)"
                )
            adv, actor = self.adversary_network[g], self.actor_network[g]
            if self._gk(g, "perturbation") not in [unravel_key(o) for o in adv.out_keys]:
                raise ValueError(
                    f"state adversary of group {g!r} must write {self._gk(g, 'perturbation')}, its out_keys are {adv.out_keys}"
                )
            reads = [unravel_key(i) for i in actor.in_keys]
            if self._gk(g, "observation") not in reads and self._gk(g, "observation_history") not in reads:
                raise ValueError(
                    f"actor of group {g!r} must read {self._gk(g, 'observation')} or "
                    f"{self._gk(g, 'observation_history')} (RMAAC feeds it s̃ = f(s, b)); its in_keys are {actor.in_keys}"
                )

    def _set_in_keys(self) -> None:
        super()._set_in_keys()
        keys = set(self._in_keys)
        for g in self.groups:
            for key in self.adversary_network[g].in_keys:
                keys.add(unravel_key(key))
                keys.add(unravel_key(("next", key)))
            keys.add(self._gk(g, "true_observation"))
            keys.add(unravel_key(("next", self._gk(g, "true_observation"))))
        # Entries RMAAC recomputes and never reads from a sample (so a replay buffer need not keep
        # them, about half of an mpe2 CN transition): the perceived observation s̃ = f(s, ρ(s))
        # at s and s' (the stored one was made by an older ρ; the actors get it recomputed,
        # _actor_inputs), and every group's b at s' (the target takes ρ'(s'), _next_joint_inputs;
        # the base class drops the actions at s'). An observation a critic reads itself is kept. b at s is
        # kept only because (and where) a critic reads it: with q(s, a) critics it is not stored.
        critic_reads = {unravel_key(key) for g in self.groups for key in self.value_network[g].in_keys}
        for g in self.groups:
            if self._gk(g, "observation") not in critic_reads:
                keys.discard(self._gk(g, "observation"))
                keys.discard(unravel_key(("next", self._gk(g, "observation"))))
            keys.discard(unravel_key(("next", self._gk(g, "perturbation"))))
        self._in_keys = sorted(keys, key=str)

    def adversary_parameters(self) -> list[nn.Parameter]:
        """The state adversaries' parameters ω (one optimiser, the paper's adversary lr 0.005)."""
        return self._trainable(self.adversary_network_params)

    # ------------------------------------------------------------------ pieces
    def _perturbations(self, params: TensorDictParams, src: TensorDictBase) -> dict[str, torch.Tensor]:
        """b_g = ρ_g(s_g) for every group, deterministic (``_run`` turns exploration noise off)."""
        out = {}
        for g in self.groups:
            adv = self.adversary_network[g]  # (the target copies are copies of it, hooks included)
            x = src.get(adv.in_keys[0], None) if _direct_adversary(adv) else None
            if x is not None:
                # A plain StateAdversary: its deterministic b called directly, without a new
                # TensorDict, the exploration context and the module dispatch around it, which do
                # more work than the small network itself; tests/test_direct_paths.py checks it
                # against _run.
                modules, ctx = self._resolve(self.adversary_network, params)
                with ctx:
                    out[g] = modules[g].deterministic_perturbation(x)
                continue
            td = self._run(self.adversary_network, params, g, src)
            out[g] = td.get(self._gk(g, "perturbation"))
        return out

    def perturb(self, g: str, s: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """s̃ = f(s, b) with the loss's format; differentiable in b (f2 is reparameterised)."""
        pset = getattr(self.adversary_network[g], "pset", None)
        mask = getattr(pset, "mask", None)
        if self.perturbation == "linear":
            return linear(s, b, mask=mask)
        return gaussian(s, b, sigma=self.sigma, mask=mask)

    def _perceived(self, src: TensorDictBase, b: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {g: self.perturb(g, self._entry(src, self._gk(g, "true_observation"), "the perturbation f(s, b)"), b[g]) for g in self.groups}

    def _actor_inputs(self, src: TensorDictBase, s_tilde: Mapping[str, torch.Tensor]) -> dict[str, dict[NestedKey, torch.Tensor]]:
        """Actor inputs with s̃ = f(s, ρ(s)) recomputed: the observation itself or, for a history-dependent
        actor, the NEWEST frame of its stacked history (the older frames stay the buffer's: they were
        produced by earlier state adversaries and cannot be recomputed from one transition)."""
        out = {}
        for g in self.groups:
            reads = [unravel_key(i) for i in self.actor_network[g].in_keys]
            obs_key, hist_key = self._gk(g, "observation"), self._gk(g, "observation_history")
            if obs_key in reads:
                out[g] = {obs_key: s_tilde[g]}
            else:
                hist = self._entry(src, hist_key, f"the actor of group {g!r}")
                d = s_tilde[g].shape[-1]
                if hist.shape[-1] % d:
                    raise ValueError(f"{hist_key} has {hist.shape[-1]} features, not a multiple of obs_dim={d}")
                out[g] = {hist_key: torch.cat([hist[..., :-d], s_tilde[g]], dim=-1)}
        return out

    def _next_joint_inputs(self, nxt: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        b_next = self._perturbations(self.target_adversary_network_params, nxt)
        a_next, _ = self._actions(self.target_actor_network_params, nxt,
                                  self._actor_inputs(nxt, self._perceived(nxt, b_next)))
        joint = {self._gk(h, "action"): a for h, a in a_next.items()}
        if any(self.critic_reads_perturbation().values()):
            # (q(s, a) critics: b' only made s̃' for the target actors; a critic reads what it reads)
            joint.update({self._gk(h, "perturbation"): b for h, b in b_next.items()})
        return joint

    def _own_inputs(
        self, g: str, tensordict: TensorDictBase, a_own: torch.Tensor, b_own: torch.Tensor
    ) -> dict[NestedKey, torch.Tensor]:
        """Critic-g inputs where row i has agent i's current a_i and b_i, the others' from the buffer.

        A q(s, a) critic gets a_i only: b then reaches q_i through a_i = π_i(f(s_i, b_i)) alone (and
        the sample need not hold b)."""
        out = {}
        owns = (("action", a_own), ("perturbation", b_own)) if self.critic_reads_perturbation()[g] else (("action", a_own),)
        for name, own in owns:
            key = self._gk(g, name)
            out[key] = OwnSlot(self._entry(tensordict, key, f"the critic of group {g!r}"), own)
        return out

    # ------------------------------------------------------------------ losses
    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Agents' loss Σ_i mean −q_i at a_i = π_i(f(s_i, b_i)), b_i = ρ_i(s_i) (ρ not trained by it).

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            ``(loss, metadata)``.
        """
        self._check_layout()
        nb = tensordict.batch_dims
        with torch.no_grad():
            b = self._perturbations(self.adversary_network_params, tensordict)
            s_tilde = self._perceived(tensordict, b)
        a, a_params = self._actions(self.actor_network_params, tensordict, self._actor_inputs(tensordict, s_tilde))
        penalty = self._actor_penalty(a_params, nb)
        total = 0.0
        meta: dict = {}
        for g in self.groups:
            q = self._q(self._cached_detached_value_params, g, tensordict, self._own_inputs(g, tensordict, a[g], b[g]))
            total = total - self._reduce_per_agent(q, nb)
            meta[g] = {"actor_value": q.detach().mean()}
        return total + penalty, meta

    def loss_adversary(self, tensordict: TensorDictBase, *, diagnostics: bool = True) -> tuple[torch.Tensor, dict]:
        """State adversaries' loss Σ_i mean +q_i(s, π_i(f(s_i, ρ_i(s_i))), ρ_i(s_i)) (descent on the agents' value).

        Gradients reach ω through b directly (critics that read b) and, unless ``reg=False``, through
        a = π(f(s, b)); a q(s, a) critic gives it the second path only. Neither the critics nor the
        actors are trained by it.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Keyword Args:
            diagnostics: also compute ``perturbation_size`` (the batch mean of max_k |b_k|) for the
                metadata (default ``True``); the training loop, which does not log it, passes
                ``False`` (a reduction over every b fewer per step).

        Returns:
            ``(loss, metadata)``.
        """
        self._check_layout()
        nb = tensordict.batch_dims
        b = self._perturbations(self.adversary_network_params, tensordict)
        s_tilde = self._perceived(tensordict, b)
        if not self.reg:
            s_tilde = {g: s.detach() for g, s in s_tilde.items()}
        a, _ = self._actions(self._cached_detached_actor_params, tensordict, self._actor_inputs(tensordict, s_tilde))
        total = 0.0
        meta: dict = {}
        for g in self.groups:
            q = self._q(self._cached_detached_value_params, g, tensordict, self._own_inputs(g, tensordict, a[g], b[g]))
            total = total + self._reduce_per_agent(q, nb)
            meta[g] = {"state_adversary_value": q.detach().mean()}
            if diagnostics:
                meta[g]["perturbation_size"] = _perturbation_size(b[g])
        return total, meta

    def _plain_actor_net(self, g: str) -> FusedMultiAgentMLP | None:
        """Group g's fused actor MLP if the actor has ``make_actors``' layout (an MLP reading ONE input
        and writing the pre-squash output, then the squash), else None."""
        actor = self.actor_network[g]
        first = actor[0] if isinstance(actor, TensorDictSequential) and len(actor) else None
        net = getattr(first, "module", None)
        if not isinstance(net, FusedMultiAgentMLP):
            return None
        if [unravel_key(k) for k in first.out_keys] != [self._gk(g, "action_param")] or len(first.in_keys) != 1:
            return None
        return net

    def _penalty_input_grad(self, net: FusedMultiAgentMLP, param: torch.Tensor | None, x: torch.Tensor,
                            nb: int, activations: list[torch.Tensor] | None) -> torch.Tensor | None:
        """∂(actor regulariser)/∂x for a group's actor input ``x`` (its one input, see
        :meth:`_plain_actor_net`) and pre-squash output ``param``, by hand
        (:func:`~torchrl_mgspa.modules.mlp_grad.input_vjp`, with the forward's ``activations``);
        None where ``net`` has no hand-written derivative."""
        if param is None:
            return None
        # _actor_penalty: actor_reg · Σ_agents reduce_batch mean_d(u²)  ⇒  ∂/∂u = actor_reg · 2u / (d · batch
        # size) for the mean over the batch, actor_reg · 2u / d for the sum
        count = param.shape[-1] * (math.prod(param.shape[:nb]) if self.reduction == "mean" else 1)
        return input_vjp(net, x.detach(), param.detach() * (2.0 * self.actor_reg / count), activations=activations)

    def loss_actor_and_adversary(self, tensordict: TensorDictBase, *,
                                 diagnostics: bool = True) -> tuple[torch.Tensor, dict]:
        """The actor and the state-adversary loss from ONE evaluation of q_i(s, π_i(f(s_i, ρ_i(s_i))), ρ_i(s_i)).

        The paper's Algorithm updates θ and ω with gradients taken at the same point (a_i = π_i(s̃_i),
        b_i = ρ_i(s_i)); :meth:`loss_actor` and :meth:`loss_adversary` evaluate that point twice (b,
        π and q forward, then again with the roles swapped). Here b flows into q through a gradient
        reversal, so ``loss_actor.backward()`` alone gives θ the gradient of ``loss_actor`` AND ω the
        gradient of ``loss_adversary`` (+q): every path from ω to q passes through b (into q itself
        and through s̃ → π → a; a q(s, a) critic has the second only). One forward and one backward
        instead of two of each. The critic is not trained by it; with ``reg=False`` the path
        b → s̃ → π is cut as in :meth:`loss_adversary`.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Keyword Args:
            diagnostics: as in :meth:`loss_adversary` (``perturbation_size`` in the metadata).

        Returns:
            ``(loss_actor, metadata)``: call ``backward`` on ``loss_actor`` only, once. The metadata
            holds ``loss_adversary`` (``-loss_actor`` without the regulariser, detached, for logging)
            and per group ``actor_value``, ``state_adversary_value`` (and ``perturbation_size``).

        Raises:
            ValueError: with ``reduction="none"``: one backward of a per-sample loss would need the
                caller's weights of every sample in the regulariser's correction; use
                :meth:`loss_actor` and :meth:`loss_adversary` then.
        """
        if self.reduction == "none":
            raise ValueError("loss_actor_and_adversary needs reduction 'mean' or 'sum' (one backward serves two "
                             "losses); with reduction='none' call loss_actor and loss_adversary")
        self._check_layout()
        nb = tensordict.batch_dims
        b = self._perturbations(self.adversary_network_params, tensordict)
        b_rev = {g: _ReverseGrad.apply(x) for g, x in b.items()}
        s_tilde = self._perceived(tensordict, b_rev if self.reg else {g: x.detach() for g, x in b.items()})
        inputs = self._actor_inputs(tensordict, s_tilde)
        penalty = 0.0
        if not (self.actor_reg and self.reg):
            # (with reg=False s̃ is detached: the regulariser cannot reach ω)
            a, a_params = self._actions(self.actor_network_params, tensordict, inputs)
            penalty = self._actor_penalty(a_params, nb)
        else:
            # The regulariser trains θ only, but on the live s̃ its gradient would also flow (reversed)
            # through s̃ into ω. That part is computed alone — an input-only backward through the
            # actors, cheaper than a second actor pass on a detached s̃ — and subtracted where the
            # gradient leaves the actors' inputs; θ gets both terms at the same point, as before.
            holders = {(g, k): {} for g, d in inputs.items() for k in d}
            inputs = {g: {k: _SubtractGrad.apply(v, holders[g, k]) for k, v in d.items()} for g, d in inputs.items()}
            nets = {g: self._plain_actor_net(g) for g in inputs}
            # (the forward's hidden activations: the hand-written input derivative needs them)
            kept: dict[str, list[torch.Tensor]] = {}
            a, a_params = self._actions(self.actor_network_params, tensordict, inputs, activations=kept)
            penalty = self._actor_penalty(a_params, nb)
            leaves = []
            for g, d in inputs.items():
                for k, v in d.items():
                    if not v.requires_grad:
                        continue
                    net = nets[g]
                    by_hand = None if net is None else self._penalty_input_grad(net, a_params[g], v, nb, kept.get(g))
                    if by_hand is not None:
                        holders[g, k]["correction"] = by_hand
                    else:
                        leaves.append(((g, k), v))
            if leaves and isinstance(penalty, torch.Tensor) and penalty.requires_grad:
                grads = torch.autograd.grad(penalty, [v for _, v in leaves], retain_graph=True, allow_unused=True)
                for (slot, _), grad in zip(leaves, grads):
                    if grad is not None:
                        holders[slot]["correction"] = grad
        total = 0.0
        meta: dict = {}
        for g in self.groups:
            q = self._q(self._cached_detached_value_params, g, tensordict, self._own_inputs(g, tensordict, a[g], b_rev[g]))
            total = total - self._reduce_per_agent(q, nb)
            value = q.detach().mean()
            meta[g] = {"actor_value": value, "state_adversary_value": value}
            if diagnostics:
                meta[g]["perturbation_size"] = _perturbation_size(b[g])
        meta["loss_adversary"] = -total.detach()
        return total + penalty, meta

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The critic, actor and state-adversary losses and their diagnostics.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            a TensorDict with exactly ``self.out_keys``: ``loss_actor``, ``loss_adversary``,
            ``loss_value`` and the detached diagnostics, over all groups and per group.
        """
        loss_value, meta = self.loss_value(tensordict)
        loss_actor, meta_actor = self.loss_actor(tensordict)
        loss_adversary, meta_adv = self.loss_adversary(tensordict)
        losses = {"loss_actor": loss_actor, "loss_adversary": loss_adversary, "loss_value": loss_value}
        return self._forward_output(losses, meta, meta_actor, meta_adv)
