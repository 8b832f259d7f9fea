"""MADDPGLoss: keys, TD targets, the MADDPG actor gradient, target networks and group layouts."""

from __future__ import annotations


import pytest
import torch
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from torchrl_mgspa.modules.actors import GroupSpec, make_actors, make_collector_policy
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import FlatSoftUpdate, MADDPGLoss
from torchrl_mgspa.objectives.synthetic import random_batch

# simple_adversary's layout: MPE adversary (predator) group of 1 agent (obs 8), agent group of 2 (obs 10).
MIXED = {
    "adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
    "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5))),
}
SINGLE = {"agents": GroupSpec(3, 6, Bounded(-1.0, 1.0, (3, 2)))}


def _loss(specs, **kw):
    # the actor regulariser is tested in test_actor_reg.py; here the loss is the paper's −q alone
    kw.setdefault("actor_reg", 0.0)
    actors = make_actors(specs, num_cells=(16, 16))
    critics = make_critics(specs, num_cells=(16, 16))
    return MADDPGLoss(actors, critics, **kw), actors, critics


def _q(critic, td, overrides):
    """Independent evaluation of a critic module on td with some inputs replaced."""
    td = td.select(*critic.in_keys, strict=False).copy()
    for k, v in overrides.items():
        td.set(k, v)
    return critic(td).get(critic.out_keys[0])


def test_set_keys_rejects_unknown_key():
    loss, _, _ = _loss(MIXED)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(rewards="r")


def test_set_keys_renames_the_reward_leaf():
    loss, _, _ = _loss(MIXED)
    batch = random_batch(MIXED, 8)
    for g in MIXED:
        batch["next", g, "r2"] = batch["next", g, "reward"] + 100.0
    before = loss.value_targets(batch)
    loss.set_keys(reward="r2")
    after = loss.value_targets(batch)
    for g in MIXED:
        torch.testing.assert_close(after[g] - before[g], torch.full_like(before[g], 100.0))


def test_td_target_bootstraps_on_truncation_not_on_termination():
    loss, actors, critics = _loss(MIXED)
    loss.make_value_estimator(gamma=0.9)
    batch = random_batch(MIXED, 6)
    # rows 0-1: terminated; rows 2-3: truncated only (episode limit); rows 4-5: neither.
    for g in MIXED:
        batch["next", g, "terminated"][:2] = True
        batch["next", g, "done"][:4] = True
        batch["next", g, "truncated"][2:4] = True
    # Targets start as exact copies, so the online modules give q'(s', π'(o')) independently.
    nxt = batch["next"]
    next_actions = {g: actors[g](nxt.select((g, "observation")).copy())[g, "action"] for g in MIXED}
    overrides = {(g, "action"): a for g, a in next_actions.items()}
    y = loss.value_targets(batch)
    for g in MIXED:
        with torch.no_grad():
            q_next = _q(critics[g], nxt, overrides)
        r = nxt[g, "reward"]
        torch.testing.assert_close(y[g][:2], r[:2])
        torch.testing.assert_close(y[g][2:], r[2:] + 0.9 * q_next[2:])
        assert (q_next[2:].abs() > 1e-6).all()


def test_root_done_flags_are_expanded_when_groups_have_none():
    loss, _, _ = _loss(SINGLE)
    batch = random_batch(SINGLE, 4)
    ref = loss.value_targets(batch)
    del batch["next", "agents", "terminated"]
    del batch["next", "agents", "done"]
    batch["next", "terminated"] = torch.tensor([[True], [False], [False], [True]])
    batch["next", "done"] = batch["next", "terminated"].clone()
    y = loss.value_targets(batch)["agents"]
    r = batch["next", "agents", "reward"]
    torch.testing.assert_close(y[[0, 3]], r[[0, 3]])
    torch.testing.assert_close(y[[1, 2]], ref["agents"][[1, 2]])


def test_actor_loss_uses_own_policy_action_and_others_from_buffer():
    loss, actors, critics = _loss(MIXED)
    batch = random_batch(MIXED, 5)
    expected = 0.0
    with torch.no_grad():
        pi = {g: actors[g](batch.select((g, "observation")).copy())[g, "action"] for g in MIXED}
        for g, s in MIXED.items():
            for i in range(s.n_agents):
                a = batch[g, "action"].clone()
                a[:, i] = pi[g][:, i]
                q = _q(critics[g], batch, {(g, "action"): a})[:, i]
                expected = expected - q.mean()
    got, _ = loss.loss_actor(batch)
    torch.testing.assert_close(got, expected)
    # Changing an agent's OWN buffer action cannot change its term; changing another's does.
    b2 = batch.clone()
    b2["adversary", "action"] = torch.rand_like(b2["adversary", "action"])
    g_adv_only = loss._q(loss.value_network_params, "adversary", b2, loss._actor_action_inputs("adversary", b2, pi["adversary"]))
    g_adv_ref = loss._q(loss.value_network_params, "adversary", batch, loss._actor_action_inputs("adversary", batch, pi["adversary"]))
    torch.testing.assert_close(g_adv_only, g_adv_ref)
    assert not torch.allclose(loss.loss_actor(b2)[0], got)


def test_actor_loss_trains_actors_only_and_critic_loss_critics_only():
    loss, _, _ = _loss(MIXED)
    batch = random_batch(MIXED, 8)
    la, _ = loss.loss_actor(batch)
    la.backward()
    assert all(p.grad is None for p in loss.critic_parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.actor_parameters() if p.ndim > 1)
    for p in loss.actor_parameters():
        p.grad = None
    lv, _ = loss.loss_value(batch)
    lv.backward()
    assert all(p.grad is None for p in loss.actor_parameters())
    assert all(p.grad is not None for p in loss.critic_parameters())


def test_per_agent_gradients_are_independent():
    # With one network per agent, agent 0's actor gets gradient only from q_0.
    loss, _, _ = _loss(SINGLE)
    batch = random_batch(SINGLE, 8)
    la, _ = loss.loss_actor(batch)
    la.backward()
    w = loss.actor_network_params["agents", "module", "0", "module", "params"]
    grads = {k: v.grad for k, v in w.items(True, True) if v.grad is not None}
    assert grads and all(gr.shape[0] == 3 for gr in grads.values())
    assert all(gr.abs().flatten(1).sum(1).gt(0).all() for gr in grads.values())


@pytest.mark.parametrize("updater_cls", [SoftUpdate, FlatSoftUpdate], ids=["torchrl", "flat"])
@pytest.mark.parametrize("specs", [MIXED, SINGLE], ids=["mixed", "single"])
def test_targets_follow_soft_update(specs, updater_cls):
    loss, _, _ = _loss(specs)
    tau = 0.2
    updater = updater_cls(loss, tau=tau)
    opt = torch.optim.Adam(loss.actor_parameters() + loss.critic_parameters(), lr=0.05)
    batch = random_batch(specs, 16)
    for name in ("actor_network", "value_network"):
        torch.testing.assert_close(getattr(loss, f"{name}_params").data, getattr(loss, f"target_{name}_params").data)
    out = loss(batch)
    opt.zero_grad()
    (out["loss_value"] + out["loss_actor"]).backward()
    opt.step()
    old_targets = {n: getattr(loss, f"target_{n}_params").data.clone() for n in ("actor_network", "value_network")}
    for n in old_targets:
        online = getattr(loss, f"{n}_params").data
        assert not torch.allclose(torch.cat([v.flatten() for v in online.values(True, True)]),
                                  torch.cat([v.flatten() for v in old_targets[n].values(True, True)]))
    for _ in range(2):  # twice: FlatSoftUpdate's lists are taken at the first step
        old_targets = {n: getattr(loss, f"target_{n}_params").data.clone() for n in old_targets}
        updater.step()
        for n, old in old_targets.items():
            online = getattr(loss, f"{n}_params").data
            new = getattr(loss, f"target_{n}_params").data
            for key, v in new.items(True, True):
                torch.testing.assert_close(v, (1 - tau) * old[key] + tau * online[key])


def test_collector_policy_shares_the_trained_parameters():
    loss, actors, _ = _loss(MIXED)
    policy = make_collector_policy(actors)
    batch = random_batch(MIXED, 4)
    before = policy(batch.select(*policy.in_keys).copy())["agent", "action"].detach().clone()
    opt = torch.optim.Adam(loss.actor_parameters(), lr=0.1)
    la, _ = loss.loss_actor(batch)
    la.backward()
    opt.step()
    after = policy(batch.select(*policy.in_keys).copy())["agent", "action"]
    assert not torch.allclose(before, after)


def test_critic_loss_decreases_on_a_fixed_batch():
    loss, _, _ = _loss(MIXED)
    batch = random_batch(MIXED, 64)
    opt = torch.optim.Adam(loss.critic_parameters(), lr=0.01)
    first = None
    for _ in range(60):
        lv, _ = loss.loss_value(batch)
        first = lv.item() if first is None else first
        opt.zero_grad()
        lv.backward()
        opt.step()
    assert lv.item() < 0.5 * first


def test_bad_modules_are_rejected():
    actors = make_actors(MIXED)
    with pytest.raises(ValueError, match="same groups"):
        MADDPGLoss(actors, {"agent": make_critics(MIXED)["agent"]})
    # A critic that only sees its own group is not centralised across groups.
    local = make_critics({"agent": MIXED["agent"]})["agent"]
    critics = make_critics(MIXED)
    critics["agent"] = local
    loss = MADDPGLoss(actors, critics)
    with pytest.raises(ValueError, match="centralised over all groups"):
        loss(random_batch(MIXED, 2))
    with pytest.raises(ValueError, match="loss_function"):
        MADDPGLoss(actors, make_critics(MIXED), loss_function="huber")
    with pytest.raises(ValueError, match="TD0"):
        MADDPGLoss(actors, make_critics(MIXED)).make_value_estimator("GAE")


def test_forward_output_is_a_loss_tensordict():
    loss, _, _ = _loss(MIXED)
    out = loss(random_batch(MIXED, 8))
    assert out["loss_value"].requires_grad and out["loss_actor"].requires_grad
    assert not out["pred_value"].requires_grad and not out["agent", "td_error"].requires_grad
    assert torch.isfinite(out["loss_value"]) and torch.isfinite(out["loss_actor"])


def test_exploration_is_off_inside_the_losses():
    # Even actors that carry an exploration module act deterministically in the loss.
    from tensordict.nn import TensorDictSequential

    from torchrl_mgspa.modules.actors import make_exploration

    actors = make_actors(MIXED, num_cells=(16, 16))
    noise = make_exploration(MIXED, sigma_init=0.5)
    noisy = {g: TensorDictSequential(actors[g], noise[g]) for g in MIXED}
    loss = MADDPGLoss(noisy, make_critics(MIXED, num_cells=(16, 16)))
    batch = random_batch(MIXED, 8)
    torch.testing.assert_close(loss.loss_actor(batch)[0], loss.loss_actor(batch)[0])
    torch.testing.assert_close(loss.loss_value(batch)[0], loss.loss_value(batch)[0])
