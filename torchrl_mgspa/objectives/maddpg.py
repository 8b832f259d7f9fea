"""MADDPG (Lowe et al., 2017) as a torchrl LossModule over any number of groups."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_mgspa.objectives.common import MultiGroupLoss, OwnSlot, as_rows, replace_own, scale_grad

__all__ = ["MADDPGLoss", "OTHER_ACTIONS"]

#: accepted values of ``MADDPGLoss(other_actions=...)``
OTHER_ACTIONS = ("buffer", "policy")


class MADDPGLoss(MultiGroupLoss):
    """MADDPG: per-agent centralised critics q_i(s, a_1..a_N) and deterministic decentralised actors.

    Critic (TD(0), targets from the target actors and target critics, all groups)::

        y_i = r_i + γ (1 − terminated_i) q'_i(s', π'_1(o'_1), ..., π'_N(o'_N))
        L_critic = Σ_i mean_batch (q_i(s, a) − y_i)²

    Actor (the MADDPG paper's gradient: agent i's own action from its current policy, every other
    agent's action FROM THE BUFFER, as in Lowe et al. eq. 6 and openai/maddpg)::

        L_actor = Σ_i mean_batch −q_i(s, a_1, ..., π_i(o_i), ..., a_N)

    Sums over agents (means over the batch) give each agent's network exactly the gradient of its
    own loss. ``terminated`` stops bootstrapping; truncation (mpe2's episode limit) does not.

    What the modules read: the critics read every group's ``state_key`` (``true_observation`` by
    default, see :func:`~torchrl_mgspa.modules.critics.make_critics`) and actions; the actors read
    ``(g, "observation")``. In the robust setting that is the PERTURBED observation (what the agent
    really sees), so a MADDPG baseline trained in a perturbed env learns on what it acts on. (The
    paper's public RMAAC code updates its actors on the clean observation while acting on perturbed
    ones; we do not copy that, see docs/algorithms.md.)

    Args:
        actors: ``dict[group, module]`` writing ``(g, "action")``, e.g.
            :func:`~torchrl_mgspa.modules.actors.make_actors`. Their parameters are the loss's
            ``actor_network_params`` (shared, so a collector policy built on them sees the updates).
        critics: ``dict[group, module]`` writing ``(g, "state_action_value")`` ``(*B, n_g, 1)`` and reading
            every group's ``(h, "action")``, e.g. :func:`~torchrl_mgspa.modules.critics.make_critics`.
            Rows must be independent (q_i reads only row i of a per-agent input, see
            :class:`~torchrl_mgspa.modules.critics.CentralisedCritic`).

    Keyword Args:
        loss_function: ``"l2"`` (default), ``"l1"`` or ``"smooth_l1"`` for the critic.
        actor_reg: weight of openai/maddpg's actor regulariser Σ_i mean(pre-squash output²)
            (default 1e-3, as there; 0 disables it). Keeps the tanh out of saturation.
        other_actions: where the actor loss takes the OTHER agents' actions from. ``"buffer"``
            (default): the replay sample's, as in Lowe et al. and openai/maddpg. ``"policy"``: every
            agent's current-policy action π_j(o_j) (detached: agent i's network still gets only
            ∂q_i/∂a_i), which is what torchrl's DDPG loss and BenchMARL's MADDPG do. With a
            shared-parameter critic (``make_critics(..., share_params=True)``) every agent's row is
            then the same joint vector, so the critic runs once per sample instead of once per agent.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch; agents and groups
            are always summed (:class:`~torchrl_mgspa.objectives.common.MultiGroupLoss`).
        delay_actor: accepted for torchrl's DDPG signature; must be True (the target value uses the
            target actors π').
        delay_value: accepted for torchrl's DDPG signature; must be True (target critics q').

    Per-step call pattern (the paper's Algorithm: one critic step, then K "iteration steps" of the
    actors, then the soft target update)::

        loss = MADDPGLoss(actors, critics)
        loss.make_value_estimator(gamma=0.95)          # TD(0); 0.95 is also the default
        updater = SoftUpdate(loss, tau=0.01)
        critic_opt = torch.optim.Adam(loss.critic_parameters(), lr=0.01)
        actor_opt = torch.optim.Adam(loss.actor_parameters(), lr=0.01)
        batch = replay_buffer.sample()
        lv, _ = loss.loss_value(batch); critic_opt.zero_grad(); lv.backward(); critic_opt.step()
        for _ in range(iterations):
            la, _ = loss.loss_actor(batch); actor_opt.zero_grad(); la.backward(); actor_opt.step()
        updater.step()

    ``loss(batch)`` computes both and returns a TensorDict with exactly ``loss.out_keys``:
    ``loss_actor``, ``loss_value``, the detached diagnostics ``pred_value``, ``target_value`` and
    ``td_error`` (the mean squared TD error) over all groups, and per group ``(g, "pred_value")``,
    ``(g, "target_value")``, ``(g, "td_error")`` and ``(g, "actor_value")``; ``select_out_keys``
    narrows it as for any torchrl loss. ``loss_value`` also writes the per-sample priority into the
    sample (``tensor_keys.priority``, see :class:`~torchrl_mgspa.objectives.common.MultiGroupLoss`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_mgspa.modules.actors import GroupSpec, make_actors
        >>> from torchrl_mgspa.modules.critics import make_critics
        >>> from torchrl_mgspa.objectives import MADDPGLoss
        >>> specs = {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
        ...          "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}
        >>> loss = MADDPGLoss(make_actors(specs), make_critics(specs, state_key="observation"))
        >>> B = 16
        >>> def group(n, d):
        ...     return {"observation": torch.randn(B, n, d), "action": torch.rand(B, n, 5)}
        >>> def nxt(n, d):
        ...     return {"observation": torch.randn(B, n, d), "reward": torch.randn(B, n, 1),
        ...             "done": torch.zeros(B, n, 1, dtype=torch.bool),
        ...             "terminated": torch.zeros(B, n, 1, dtype=torch.bool)}
        >>> batch = TensorDict({"adversary": group(1, 8), "agent": group(2, 10),
        ...                     "next": {"adversary": nxt(1, 8), "agent": nxt(2, 10)}}, [B])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_value']
        >>> out["agent", "actor_value"].shape, batch["td_error"].shape
        (torch.Size([]), torch.Size([16]))
        >>> updater = SoftUpdate(loss, tau=0.01)
    """

    def __init__(
        self,
        actors: Mapping[str, TensorDictModuleBase],
        critics: Mapping[str, TensorDictModuleBase],
        *,
        loss_function: str = "l2",
        actor_reg: float = 1e-3,
        other_actions: str = "buffer",
        reduction: str = "mean",
        delay_actor: bool = True,
        delay_value: bool = True,
    ) -> None:
        if other_actions not in OTHER_ACTIONS:
            raise ValueError(f"other_actions must be one of {', '.join(map(repr, OTHER_ACTIONS))}, got {other_actions!r}")
        super().__init__(actors, critics, loss_function=loss_function, actor_reg=actor_reg, reduction=reduction,
                         delay_actor=delay_actor, delay_value=delay_value)
        self.other_actions = other_actions

    # ------------------------------------------------------------------ hook (M3DDPG overrides it)
    def _actor_action_inputs(
        self, g: str, tensordict: TensorDictBase, own: torch.Tensor, current: Mapping[str, torch.Tensor] | None = None
    ) -> dict[NestedKey, torch.Tensor]:
        """Critic-g action inputs of the actor loss: row i has a_i = π_i(o_i), the others from the
        buffer (``other_actions="buffer"``) or from ``current``, every group's policy actions."""
        key = self._gk(g, "action")
        if self.other_actions == "buffer":
            return {key: OwnSlot(self._entry(tensordict, key, f"the critic of group {g!r}"), own)}
        inputs = {self._gk(h, "action"): a.detach() for h, a in current.items() if h != g}
        n = own.shape[-2]
        if getattr(getattr(self.value_network[g], "net", None), "share_params", False):
            # Every row is the same joint vector, so (with shared critic parameters) every q_i is the
            # same function of it: hand the critic ONE vector (it then runs once per sample) and
            # scale the gradient into the actions by 1/n. Slot k then receives (1/n)·Σ_i ∂q_i/∂a_k =
            # ∂q_k/∂a_k, exactly what the per-row form (row i: only a_i live) gives it.
            inputs[key] = scale_grad(own, 1.0 / n)
        else:
            inputs[key] = replace_own(as_rows(own.detach(), n), own)
        return inputs

    def _actor_value(
        self, g: str, tensordict: TensorDictBase, own: torch.Tensor, current: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, int]]:
        """q_g of the actor loss, ``(*B, n_g, 1)``, differentiable in ``own``, and counts for the
        metadata (none here; M3DDPG overrides it and counts its closed-form samples)."""
        inputs = self._actor_action_inputs(g, tensordict, own, current)
        return self._q(self._cached_detached_value_params, g, tensordict, inputs), {}

    # ------------------------------------------------------------------ losses
    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Actor loss Σ_g Σ_i −q_i(s, a_1, ..., π_i(o_i), ..., a_N), reduced over the batch; critics are
        not trained by it.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            ``(loss, metadata)``; the metadata holds ``actor_value`` per group (detached).
        """
        self._check_layout()
        nb = tensordict.batch_dims
        own, own_params = self._actions(self.actor_network_params, tensordict)
        penalty = self._actor_penalty(own_params, nb)
        total = 0.0
        meta: dict = {}
        for g in self.groups:
            q, counts = self._actor_value(g, tensordict, own[g], own)
            total = total - self._reduce_per_agent(q, nb)
            meta[g] = {"actor_value": q.detach().mean()}
            for name, n in counts.items():
                meta[name] = meta.get(name, 0) + n
        return total + penalty, meta

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both losses and their diagnostics.

        Args:
            tensordict: a replay-buffer sample with the layout of docs/design.md.

        Returns:
            a TensorDict with exactly ``self.out_keys``: ``loss_actor``, ``loss_value`` and the
            detached diagnostics, over all groups and per group.
        """
        loss_value, meta = self.loss_value(tensordict)
        loss_actor, meta_actor = self.loss_actor(tensordict)
        return self._forward_output({"loss_actor": loss_actor, "loss_value": loss_value}, meta, meta_actor)
