"""M3DDPG (Li et al., AAAI 2019): MADDPG with a one-step minimax perturbation of the other agents' actions."""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

from torchrl_mgspa.modules.critics import CentralisedCritic
from torchrl_mgspa.modules.mlp_grad import certify_affine, input_gradient, is_piecewise_linear, relu_pass
from torchrl_mgspa.objectives.common import as_rows, replace_own
from torchrl_mgspa.objectives.maddpg import MADDPGLoss

__all__ = ["M3DDPGLoss"]


def _check_eps(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


class M3DDPGLoss(MADDPGLoss):
    """M3DDPG: MADDPG whose critic values are taken at the worst case of a one-step linearised attack.

    For the critic q_i of agent i, every OTHER agent's action is moved against q_i, per agent j and
    per sample, along the normalised gradient (Li et al., eq. 9-12, "multi-agent adversarial learning")::

        a_j* = a_j + ε_j · normalize_L2(∇_{a_j} (−q_i(s, a)))      (j ≠ i; agent i keeps a_i)

    with ε_j = ``epsilon_opponent`` when j is in another team than i and ``epsilon_team`` when j is
    a teammate. The step is applied (as the paper says) in BOTH:

    * the target value: y_i = r_i + γ (1 − terminated_i) q'_i(s', a'*) with a' = π'(o') and the
      gradient taken on the target critic q'_i;
    * the actor loss: L = Σ_i mean −q_i(s, a*_1, ..., π_i(o_i), ..., a*_N), the others' a_j from the
      buffer, the gradient taken at a_i = π_i(o_i).

    The perturbation is a constant for the backward pass (no gradient flows through ∇q, as in the
    paper's first-order approximation). Perturbed actions are NOT clipped to the action box: the
    step is tiny (ε ≤ 1e-3 by default), clipping would change its norm and direction, and the
    paper does not clip.

    The public M3DDPG code computes the perturbed q for the actor and then does not use it, and it
    applies one rate to every agent in the target; this implementation follows the paper instead
    (docs/algorithms.md).

    Args:
        actors: as for :class:`~torchrl_mgspa.objectives.MADDPGLoss`.
        critics: as for :class:`~torchrl_mgspa.objectives.MADDPGLoss`.

    Keyword Args:
        epsilon_opponent: step for agents of another team (default 1e-3, the public code's ``adv_eps``).
        epsilon_team: step for teammates (default 1e-5, the public code's ``adv_eps_s``).
        teams: ``dict[group, team label]``; groups with the same label are teammates. Default: every
            group is its own team (right for mpe2's "adversary" vs "agent" groups); give e.g.
            ``{"speaker": 0, "listener": 0}`` for a cooperative task split into several groups.
        loss_function: critic distance, ``"l2"`` (default), ``"l1"`` or ``"smooth_l1"``.
        actor_reg: weight of openai/maddpg's actor regulariser Σ_i mean(pre-squash output²)
            (default 1e-3, as there; 0 disables it). Keeps the tanh out of saturation.
        closed_form: evaluate the attacked point without a second critic pass where that is exact
            (default True; False always runs the generic autograd form). A ReLU critic is affine
            between its activation boundaries: with ∇ the input gradient at a and Δ the attack,
            q(a + Δ) = q(a) + ∇·Δ and ∇q(a + Δ) = ∇ whenever no unit changes sign on the segment
            from a to a + Δ. That is certified per sample and row
            (:func:`~torchrl_mgspa.modules.mlp_grad.certify_affine`); the samples
            it does not certify are evaluated at a + Δ directly. So the minimax step costs one
            hand-written input gradient instead of a critic forward and backward, with the same
            values and gradients up to float rounding (tests/test_losses_m3ddpg.py). Critics that
            are not fused Linear/ReLU stacks take the generic form. The metadata of ``loss_value``
            and ``loss_actor`` count the samples evaluated in closed form (``closed_form_samples``)
            and those of them re-evaluated at the attacked point (``closed_form_recomputed``).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch (agents and groups
            are always summed).
        delay_actor: must be True (target actors π'), as for :class:`~torchrl_mgspa.objectives.MADDPGLoss`.
        delay_value: must be True (target critics q').

    Per-step call pattern: the same as :class:`~torchrl_mgspa.objectives.MADDPGLoss`
    (``loss_value``, then ``iterations`` × ``loss_actor``, then ``SoftUpdate.step()``).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_mgspa.modules.actors import GroupSpec, make_actors
        >>> from torchrl_mgspa.modules.critics import make_critics
        >>> from torchrl_mgspa.objectives import M3DDPGLoss
        >>> from torchrl_mgspa.objectives.synthetic import random_batch
        >>> specs = {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
        ...          "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}
        >>> loss = M3DDPGLoss(make_actors(specs), make_critics(specs), epsilon_opponent=1e-3, epsilon_team=1e-5)
        >>> out = loss(random_batch(specs, 16))
        >>> out["loss_value"].shape, out["loss_actor"].shape
        (torch.Size([]), torch.Size([]))
    """

    def __init__(
        self,
        actors: Mapping[str, TensorDictModuleBase],
        critics: Mapping[str, TensorDictModuleBase],
        *,
        epsilon_opponent: float = 1e-3,
        epsilon_team: float = 1e-5,
        teams: Mapping[str, Hashable] | None = None,
        loss_function: str = "l2",
        actor_reg: float = 1e-3,
        closed_form: bool = True,
        reduction: str = "mean",
        delay_actor: bool = True,
        delay_value: bool = True,
    ) -> None:
        if not isinstance(closed_form, bool):
            raise ValueError(f"closed_form must be True or False, got {closed_form!r}")
        super().__init__(actors, critics, loss_function=loss_function, actor_reg=actor_reg, reduction=reduction,
                         delay_actor=delay_actor, delay_value=delay_value)
        self.closed_form = closed_form
        self.epsilon_opponent = _check_eps(epsilon_opponent, "epsilon_opponent")
        self.epsilon_team = _check_eps(epsilon_team, "epsilon_team")
        if teams is None:
            teams = {g: g for g in self.groups}
        if not isinstance(teams, Mapping) or set(teams) != set(self.groups):
            got = sorted(teams) if isinstance(teams, Mapping) else type(teams).__name__
            raise ValueError(f"teams must map every group {self.groups} to a team label, got {got}")
        self.teams = dict(teams)

    def step_size(self, g: str, h: str) -> float:
        """ε of an agent of group h in the critic of an agent of group g: ``epsilon_team`` within a
        team, else ``epsilon_opponent`` (agent i itself is never moved, see :meth:`_attack_step`)."""
        return self.epsilon_team if self.teams[g] == self.teams[h] else self.epsilon_opponent

    def minimax_actions(
        self,
        g: str,
        src: TensorDictBase,
        actions: Mapping[NestedKey, torch.Tensor],
        *,
        target: bool = False,
    ) -> dict[NestedKey, torch.Tensor]:
        """The one-step minimax joint actions of every critic agent of group g (detached).

        Args:
            g: the critic's group.
            src: tensordict holding the critic's state inputs (the batch, or its ``"next"``).
            actions: every group's action key -> ``(*B, n_h, d)`` (shared) or ``(*B, n_g, n_h, d)`` (per row).

        Keyword Args:
            target: take the gradient on the target critic (target value) instead of the online one.

        Returns:
            action key -> ``(*B, n_g, n_h, d)``: row i is agent i's attacked joint action.
        """
        params = self.target_value_network_params if target else self._cached_detached_value_params
        nb = src.batch_dims
        groups_of = self._action_key_groups()
        own = actions[self._gk(g, "action")]
        n_g = own.shape[-2] if own.ndim == nb + 2 else own.shape[-3]
        rows = {key: (as_rows(a, n_g) if a.ndim == nb + 2 else a).detach().clone().requires_grad_(True) for key, a in actions.items()}
        with torch.enable_grad():
            q = self._q(params, g, src, rows)
            # Rows and samples are independent, so the gradient of the sum is every q_i's own gradient.
            grads = torch.autograd.grad(q.sum(), list(rows.values()))
        return {key: a.detach() + self._attack_step(g, groups_of[key], grad)
                for (key, a), grad in zip(rows.items(), grads)}

    def _attack_step(self, g: str, h: str, grad: torch.Tensor) -> torch.Tensor:
        """Δ = ε_j · normalize_L2(−∇_{a_j} q_i) for every critic row i of group g and agent j of group
        h; ``grad`` is ``∇_{a_h} q`` ``(*B, n_g, n_h, d)`` (Δ is 0 where j is i)."""
        delta = grad * (-self.step_size(g, h) / grad.norm(dim=-1, keepdim=True).clamp_min(1e-12))
        if g == h:  # agent i keeps its own action: row i, slot i
            delta.diagonal(dim1=-3, dim2=-2).zero_()
        return delta

    def _closed_form_attack(
        self,
        g: str,
        src: TensorDictBase,
        actions: Mapping[NestedKey, torch.Tensor],
        *,
        target: bool,
        own: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, dict[str, int]] | None:
        """Critic g's value at the minimax joint actions of :meth:`minimax_actions`, in closed form.

        ``actions``: every group's action key -> ``(*B, n_h, d)``, the same joint action for every
        row; with ``own`` ``(*B, n_g, d)`` (the actor loss), row i's own slot holds ``own[..., i, :]``
        instead. Returns ``(q, g_own, counts)``: q ``(*B, n_g, 1)`` at the attacked actions, (with
        ``own``) row i's gradient with respect to its own action there, ``(*B, n_g, d)``, no graph,
        and the counts of samples (``closed_form_samples``) and of those re-evaluated at the attacked
        point (``closed_form_recomputed``). None where the closed form does not apply (the caller
        then takes the generic path).
        """
        if not self.closed_form:
            return None
        params = self.target_value_network_params if target else self._cached_detached_value_params
        modules, ctx = self._resolve(self.value_network, params)
        critic = modules[g]
        if not (isinstance(critic, CentralisedCritic) and is_piecewise_linear(critic.net)):
            return None
        groups_of = {unravel_key(k): h for k, h in self._action_key_groups().items()}
        keys = list(groups_of)
        if [unravel_key(k) for k in critic.in_keys[len(critic.static_keys):]] != keys:
            return None
        own_key = unravel_key(self._gk(g, "action"))
        net, batch, n_g = critic.net, tuple(src.batch_size), critic.n_agents
        start, stop = critic.static_dim, critic.joint_dim
        with ctx, torch.no_grad():
            # Agent-major (n_g, B, ·) throughout: the layout of the critic's batched matmuls.
            td = TensorDict({k: self._entry(src, k, f"the critic of group {g!r}") for k in critic.static_keys},
                            batch_size=src.batch_size, device=src.device)
            for k in keys:
                td.set(k, actions[k])
            if own is None:  # the same joint vector (the target policies') for every row
                pre = net.first_layer(critic.joint_input(td))
                pre = pre.expand(n_g, *pre.shape[1:])
            else:  # the buffer's joint vector (its product made once per round), row i's own slot moved to π_i(o_i)
                joint = self._round_product(src, params, (g, "joint"), lambda: critic.joint_features(td))
                pre = joint + net.own_slot_products(own - actions[own_key], critic.column_offset(own_key))
            relu = relu_pass(net, pre)
            # (contiguous: the per-block slices and reductions below read it row by row)
            grad = input_gradient(net, relu.grad_pre, start, stop).transpose(0, 1).contiguous()  # (B, n_g, A)
            # The attack of minimax_actions, per action block: a_j += ε_j · normalize(−∇_{a_j} q_i).
            deltas, offset, own_at, bound_sq = [], 0, None, 0.0
            for k in keys:
                n_h, d = critic.in_shapes[k]
                g_k = grad[..., offset:offset + n_h * d].unflatten(-1, (n_h, d))
                deltas.append(self._attack_step(g, groups_of[k], g_k).flatten(-2))
                # ‖Δ‖ of row i is at most √Σ_{j≠i} ε_j² (each block is a unit direction times ε_j)
                bound_sq += self.step_size(g, groups_of[k]) ** 2 * (n_h - (groups_of[k] == g))
                if k == own_key:
                    own_at = (offset, d)
                offset += n_h * d
            delta = deltas[0] if len(deltas) == 1 else torch.cat(deltas, -1)  # (B, n_g, A)
            q = relu.value.transpose(0, 1) + (grad * delta).sum(-1, keepdim=True)  # (B, n_g, 1)

            def own_slots(g_cols: torch.Tensor) -> torch.Tensor:  # row i's gradient in ITS slot, (B, n_g, d)
                o, d = own_at
                return g_cols[..., o:o + n_g * d].unflatten(-1, (n_g, d)).diagonal(dim1=-3, dim2=-2).movedim(-1, -2)

            g_own = own_slots(grad) if own is not None else None
            certified = certify_affine(net, relu, math.sqrt(bound_sq), start, stop).all(0)  # (B,)
            counts = {"closed_form_samples": certified.numel(), "closed_form_recomputed": 0}
            if not bool(certified.all()):
                # Near an activation boundary: evaluate those samples at the attacked point itself.
                idx = (~certified).nonzero().squeeze(-1)
                counts["closed_form_recomputed"] = idx.numel()
                moved = net.first_layer(delta.index_select(0, idx), start, stop, bias=False)
                exact = relu_pass(net, pre.index_select(1, idx) + moved, with_grad=own is not None)
                q = q.index_copy(0, idx, exact.value.transpose(0, 1))
                if own is not None:
                    g_exact = input_gradient(net, exact.grad_pre, start, stop).transpose(0, 1)
                    g_own = g_own.index_copy(0, idx, own_slots(g_exact))
            q = q.reshape(*batch, n_g, 1)
            if g_own is not None:
                g_own = g_own.reshape(*batch, n_g, g_own.shape[-1])
        return q, g_own, counts

    def _next_value(self, g, nxt, joint):
        keys = self._action_key_groups()
        res = self._closed_form_attack(g, nxt, {k: joint[k] for k in keys}, target=True)
        return super()._next_value(g, nxt, joint) if res is None else (res[0], res[2])

    def _actor_value(self, g, tensordict, own, current):
        keys = self._action_key_groups()
        res = self._closed_form_attack(g, tensordict, {k: self._entry(tensordict, k, f"the critic of group {g!r}")
                                                       for k in keys}, target=False, own=own.detach())
        if res is None:
            return super()._actor_value(g, tensordict, own, current)
        q, g_own, counts = res
        # q(s, a*) in value, ∂q_i/∂a_i at a* as the gradient into a_i = π_i(o_i): the same value and
        # actor gradient as back-propagating through the critic at a*, which is what the generic form does.
        return q + ((own - own.detach()) * g_own).sum(-1, keepdim=True), counts

    def _target_inputs(self, g, nxt, joint):
        moved = self.minimax_actions(g, nxt, {k: joint[k] for k in self._action_key_groups()}, target=True)
        return {**joint, **moved}

    def _actor_action_inputs(self, g, tensordict, own, current=None):
        keys = self._action_key_groups()
        own_key = self._gk(g, "action")
        base = {k: self._entry(tensordict, k, f"the critic of group {g!r}") for k in keys}
        # The attack is computed at a_i = π_i(o_i) (Li et al. eq. 11), then a_i is put back with its gradient.
        base[own_key] = replace_own(as_rows(base[own_key], own.shape[-2]), own.detach())
        moved = self.minimax_actions(g, tensordict, base)
        moved[own_key] = replace_own(moved[own_key], own)
        return moved
