"""MADDPGLoss(other_actions="policy"): torchrl's / BenchMARL's actor update, and its one-row fast path."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Bounded

from torchrl_mgspa.modules.actors import GroupSpec, make_actors
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import MADDPGLoss
from torchrl_mgspa.objectives.common import as_rows, replace_own
from torchrl_mgspa.objectives.synthetic import random_batch
from torchrl_mgspa.training import TrainConfig

# simple_adversary's layout: MPE adversary (predator) group of 1 agent, agent group of 2.
MIXED = {
    "adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
    "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5))),
}
CN = {"agent": GroupSpec(3, 18, Bounded(0.0, 1.0, (3, 5)))}


class _PerRowReference(MADDPGLoss):
    """The same estimator written the slow, obvious way: row i holds every agent's current action,
    only a_i with its gradient (other groups detached)."""

    def _actor_action_inputs(self, g, tensordict, own, current=None):
        inputs = {self._gk(h, "action"): a.detach() for h, a in current.items() if h != g}
        inputs[self._gk(g, "action")] = replace_own(as_rows(own.detach(), own.shape[-2]), own)
        return inputs


def _pair(specs, share, seed=0):
    torch.manual_seed(seed)
    actors = make_actors(specs, num_cells=(16, 16), share_params=share)
    critics = make_critics(specs, num_cells=(16, 16), state_key="observation", share_params=share)
    fast = MADDPGLoss(actors, critics, other_actions="policy", actor_reg=1e-3)
    ref = _PerRowReference(actors, critics, other_actions="policy", actor_reg=1e-3)
    return fast, ref


def _grads(loss, batch):
    for p in loss.actor_parameters():
        p.grad = None
    value, _ = loss.loss_actor(batch)
    value.backward()
    return value.detach(), [p.grad.clone() for p in loss.actor_parameters()]


@pytest.mark.parametrize("specs", [CN, MIXED], ids=["cn", "mixed"])
@pytest.mark.parametrize("share", [True, False], ids=["shared", "per-agent"])
def test_policy_actions_give_each_agent_only_its_own_gradient(specs, share):
    fast, ref = _pair(specs, share)
    batch = random_batch(specs, 32, generator=torch.Generator().manual_seed(1))
    v_fast, g_fast = _grads(fast, batch)
    v_ref, g_ref = _grads(ref, batch)
    torch.testing.assert_close(v_fast, v_ref)
    for a, b in zip(g_fast, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_shared_critic_runs_once_per_sample_in_the_actor_loss():
    fast, _ = _pair(CN, share=True)
    net = fast.value_network["agent"].net
    rows = []  # the agent-major pre-activation's rows: 1 where one joint vector serves every agent
    rest = net.from_first_layer
    net.from_first_layer = lambda pre: (rows.append(tuple(pre.shape)), rest(pre))[1]
    batch = random_batch(CN, 32)
    fast.loss_actor(batch)  # the plain forward: one joint row per sample
    assert rows == [(1, 32, 16)]
    with fast.frozen_critic(batch):  # the round's reused state part: still one row per sample
        fast.loss_actor(batch)
        fast.loss_actor(batch)
    assert rows[1:] == [(1, 32, 16)] * 2
    buffer_mode = MADDPGLoss(dict(fast.actor_network), dict(fast.value_network), other_actions="buffer")
    rows.clear()
    buffer_mode.loss_actor(random_batch(CN, 32))
    assert rows == [(3, 32, 16)]  # one row per agent


def test_policy_mode_reads_no_buffer_action_and_buffer_mode_does():
    fast, _ = _pair(MIXED, share=False)
    buffer_mode = MADDPGLoss(dict(fast.actor_network), dict(fast.value_network), other_actions="buffer")
    batch = random_batch(MIXED, 16)
    other = batch.clone()
    for g in MIXED:
        other[g, "action"] = torch.rand_like(other[g, "action"])
    torch.testing.assert_close(fast.loss_actor(other)[0], fast.loss_actor(batch)[0])
    assert not torch.allclose(buffer_mode.loss_actor(other)[0], buffer_mode.loss_actor(batch)[0])


def test_other_actions_is_validated():
    fast, _ = _pair(CN, share=True)
    with pytest.raises(ValueError, match="other_actions must be one of 'buffer', 'policy', got 'joint'"):
        MADDPGLoss(dict(fast.actor_network), dict(fast.value_network), other_actions="joint")
    with pytest.raises(ValueError, match="other_actions must be one of"):
        TrainConfig(algo="maddpg", other_actions="all")
    with pytest.raises(ValueError, match="other_actions='policy' is a MADDPG option"):
        TrainConfig(algo="rmaac", other_actions="policy")
    assert TrainConfig(algo="maddpg", other_actions="policy").other_actions == "policy"


def test_loss_and_config_accept_the_same_other_actions():
    # training.config stays torch-free, so it keeps its own copy of the loss's tuple (the CLI reads
    # config's); the two must agree.
    from torchrl_mgspa.objectives import maddpg
    from torchrl_mgspa.training import config

    assert tuple(maddpg.OTHER_ACTIONS) == tuple(config.OTHER_ACTIONS)
