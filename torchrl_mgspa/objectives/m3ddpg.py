"""M3DDPG (Li et al., AAAI 2019): MADDPG with a one-step minimax perturbation of the other agents' actions."""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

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
    ) -> None:
        super().__init__(actors, critics, loss_function=loss_function, actor_reg=actor_reg)
        self.epsilon_opponent = _check_eps(epsilon_opponent, "epsilon_opponent")
        self.epsilon_team = _check_eps(epsilon_team, "epsilon_team")
        if teams is None:
            teams = {g: g for g in self.groups}
        if not isinstance(teams, Mapping) or set(teams) != set(self.groups):
            got = sorted(teams) if isinstance(teams, Mapping) else type(teams).__name__
            raise ValueError(f"teams must map every group {self.groups} to a team label, got {got}")
        self.teams = dict(teams)

    def step_sizes(self, g: str, h: str, n_g: int, n_h: int, *, like: torch.Tensor) -> torch.Tensor:
        """ε of agent j of group h in the critic of agent i of group g, shape ``(n_g, n_h, 1)`` (0 where j is i)."""
        eps = self.epsilon_team if self.teams[g] == self.teams[h] else self.epsilon_opponent
        out = torch.full((n_g, n_h, 1), eps, dtype=like.dtype, device=like.device)
        if g == h:
            out = out * (1 - torch.eye(n_g, dtype=like.dtype, device=like.device)).unsqueeze(-1)
        return out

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
        own = actions[self._gk(g, self.tensor_keys.action)]
        n_g = own.shape[-2] if own.ndim == nb + 2 else own.shape[-3]
        rows = {key: (as_rows(a, n_g) if a.ndim == nb + 2 else a).detach().clone().requires_grad_(True) for key, a in actions.items()}
        with torch.enable_grad():
            q = self._q(params, g, src, rows)
            # Rows and samples are independent, so the gradient of the sum is every q_i's own gradient.
            grads = torch.autograd.grad(q.sum(), list(rows.values()))
        out = {}
        for (key, a), grad in zip(rows.items(), grads):
            h = groups_of[key]
            step = self.step_sizes(g, h, a.shape[-3], a.shape[-2], like=a)
            direction = -grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            out[key] = a.detach() + step * direction
        return out

    def _target_inputs(self, g, nxt, joint):
        moved = self.minimax_actions(g, nxt, {k: joint[k] for k in self._action_key_groups()}, target=True)
        return {**joint, **moved}

    def _actor_action_inputs(self, g, tensordict, own, current=None):
        keys = self._action_key_groups()
        own_key = self._gk(g, self.tensor_keys.action)
        base = {k: tensordict.get(k) for k in keys}
        # The attack is computed at a_i = π_i(o_i) (Li et al. eq. 11), then a_i is put back with its gradient.
        base[own_key] = replace_own(as_rows(base[own_key], own.shape[-2]), own.detach())
        moved = self.minimax_actions(g, tensordict, base)
        moved[own_key] = replace_own(moved[own_key], own)
        return moved
