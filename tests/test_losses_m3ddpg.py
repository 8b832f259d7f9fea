"""M3DDPGLoss: the minimax step lowers q, has the right per-agent norms, and is used in target AND actor loss."""

from __future__ import annotations

import copy

import pytest
import torch
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from torchrl_mgspa.modules.actors import GroupSpec, make_actors
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import M3DDPGLoss, MADDPGLoss
from torchrl_mgspa.objectives.synthetic import random_batch

MIXED = {
    "adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
    "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5))),
}
EPS_OPP, EPS_TEAM = 2e-2, 5e-3


def _pair(specs=MIXED, **kw):
    actors = make_actors(specs, num_cells=(16, 16))
    critics = make_critics(specs, num_cells=(16, 16))
    kw = {"epsilon_opponent": EPS_OPP, "epsilon_team": EPS_TEAM, **kw}
    # the actor regulariser is tested in test_actor_reg.py; here both losses are the papers' −q alone
    kw.setdefault("actor_reg", 0.0)
    return M3DDPGLoss(actors, critics, **kw), MADDPGLoss(actors, critics, actor_reg=0.0)


def _buffer_actions(loss, td):
    return {(h, "action"): td[h, "action"] for h in loss.groups}


def test_minimax_step_has_per_agent_norms_and_spares_the_agent_itself():
    loss, _ = _pair()
    td = random_batch(MIXED, 7)
    base = _buffer_actions(loss, td)
    for g, sg in MIXED.items():
        moved = loss.minimax_actions(g, td, base)
        for h, sh in MIXED.items():
            delta = moved[(h, "action")] - base[(h, "action")].unsqueeze(-3)  # (B, n_g, n_h, d)
            norms = delta.norm(dim=-1)
            for i in range(sg.n_agents):
                for j in range(sh.n_agents):
                    if g == h and i == j:
                        expected = 0.0
                    elif g == h:
                        expected = EPS_TEAM
                    else:
                        expected = EPS_OPP
                    torch.testing.assert_close(norms[:, i, j], torch.full((7,), expected), atol=1e-6, rtol=1e-4)


def test_teams_make_other_groups_teammates():
    loss, _ = _pair(teams={"adversary": "x", "agent": "x"})
    td = random_batch(MIXED, 3)
    base = _buffer_actions(loss, td)
    moved = loss.minimax_actions("agent", td, base)
    norms = (moved[("adversary", "action")] - base[("adversary", "action")].unsqueeze(-3)).norm(dim=-1)
    torch.testing.assert_close(norms, torch.full_like(norms, EPS_TEAM), atol=1e-6, rtol=1e-4)


def test_minimax_step_lowers_every_critic_value_along_the_gradient():
    # Small steps in float64 so that the first-order prediction is exact up to ReLU kinks.
    loss, _ = _pair(epsilon_opponent=1e-4, epsilon_team=2e-5)
    loss = loss.double()
    td = random_batch(MIXED, 32, dtype=torch.float64)
    base = _buffer_actions(loss, td)
    params = loss.value_network_params.detach()
    for g in MIXED:
        moved = loss.minimax_actions(g, td, base)
        q0 = loss._q(params, g, td, base)
        q1 = loss._q(params, g, td, moved)
        assert (q1 < q0).all(), f"group {g}: the minimax step raised some q_i"
        # First order: the drop is Σ_j ε_j ‖∇_{a_j} q_i‖ (a direction other than −∇/‖∇‖ drops less).
        rows = {k: v.unsqueeze(-3).expand(*v.shape[:-2], MIXED[g].n_agents, *v.shape[-2:]).clone().requires_grad_(True)
                for k, v in base.items()}
        grads = torch.autograd.grad(loss._q(params, g, td, rows).sum(), list(rows.values()))
        predicted = 0.0
        for (key, _), grad in zip(rows.items(), grads):
            h = key[0]
            norms = grad.norm(dim=-1)  # (B, n_g, n_h)
            if h == g:  # agent i's own action is not moved
                norms = norms * (1 - torch.eye(MIXED[g].n_agents, dtype=norms.dtype))
            predicted = predicted + loss.step_size(g, h) * norms.sum(-1, keepdim=True)
        torch.testing.assert_close(q0 - q1, predicted, rtol=1e-3, atol=1e-9)


def test_minimax_step_is_used_in_the_target_value():
    m3, ma = _pair()
    ma.make_value_estimator(gamma=0.9)
    m3.make_value_estimator(gamma=0.9)
    td = random_batch(MIXED, 16)
    y3, y0 = m3.value_targets(td), ma.value_targets(td)
    nxt = td["next"]
    next_actions, _ = m3._actions(m3.target_actor_network_params, nxt)
    joint = {(h, "action"): a for h, a in next_actions.items()}
    for g in MIXED:
        moved = m3.minimax_actions(g, nxt, joint, target=True)
        q_moved = m3._q(m3.target_value_network_params, g, nxt, moved)
        torch.testing.assert_close(y3[g], nxt[g, "reward"] + 0.9 * q_moved)
        assert (y3[g] < y0[g]).all()


def test_minimax_step_is_used_in_the_actor_loss():
    m3, ma = _pair()
    td = random_batch(MIXED, 16)
    l3, _ = m3.loss_actor(td)
    l0, _ = ma.loss_actor(td)
    # The attack lowers every q_i, so the actor loss −Σ q_i goes up ...
    assert l3 > l0
    # ... by the value drop of the attacked joint actions built independently here.
    own, _ = ma._actions(ma.actor_network_params, td)
    params = ma.value_network_params.detach()
    expected = 0.0
    for g, s in MIXED.items():
        base = _buffer_actions(ma, td)
        rows = dict(base)
        a = base[(g, "action")].unsqueeze(-3).expand(-1, s.n_agents, -1, -1).clone()
        idx = torch.arange(s.n_agents)
        a[:, idx, idx] = own[g].detach()
        rows[(g, "action")] = a
        moved = m3.minimax_actions(g, td, rows)
        expected = expected - ma._q(params, g, td, moved).mean(0).sum()
    torch.testing.assert_close(l3, expected)


def test_zero_epsilon_is_maddpg():
    m3, ma = _pair(epsilon_opponent=0.0, epsilon_team=0.0)
    td = random_batch(MIXED, 8)
    torch.testing.assert_close(m3.loss_actor(td)[0], ma.loss_actor(td)[0])
    torch.testing.assert_close(m3.loss_value(td)[0], ma.loss_value(td)[0])


def test_actor_gradient_flows_only_through_the_own_action():
    m3, _ = _pair()
    td = random_batch(MIXED, 8)
    la, _ = m3.loss_actor(td)
    la.backward()
    assert all(p.grad is None for p in m3.critic_parameters())
    assert all(p.grad is not None for p in m3.actor_parameters())


def test_set_keys_rejects_unknown_key_and_targets_follow_soft_update():
    m3, _ = _pair()
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        m3.set_keys(opponent_action="x")
    tau = 0.3
    updater = SoftUpdate(m3, tau=tau)
    opt = torch.optim.Adam(m3.actor_parameters() + m3.critic_parameters(), lr=0.05)
    out = m3(random_batch(MIXED, 8))
    (out["loss_value"] + out["loss_actor"]).backward()
    opt.step()
    old = m3.target_value_network_params.data.clone()
    online = m3.value_network_params.data
    assert any(not torch.allclose(old[k], online[k]) for k in old.keys(True, True))
    updater.step()
    new = m3.target_value_network_params.data
    for k in new.keys(True, True):
        torch.testing.assert_close(new[k], (1 - tau) * old[k] + tau * online[k])


def test_bad_options_are_rejected():
    actors, critics = make_actors(MIXED), make_critics(MIXED)
    with pytest.raises(ValueError, match="epsilon_opponent"):
        M3DDPGLoss(actors, critics, epsilon_opponent=-1.0)
    with pytest.raises(ValueError, match="teams"):
        M3DDPGLoss(actors, critics, teams={"agent": 0})
    with pytest.raises(ValueError, match="closed_form must be True or False"):
        M3DDPGLoss(actors, critics, closed_form="yes")


def _losses_and_grads(loss, td, which):
    loss.zero_grad(set_to_none=True)
    value, meta = loss.loss_value(td) if which == "value" else loss.loss_actor(td)
    value.backward()
    return value.detach(), {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None}, meta


def _closed_form_counts(metas):
    return {name: sum(m.get(f"closed_form_{name}", 0) for m in metas) for name in ("samples", "recomputed")}


@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("eps", [(2e-2, 5e-3), (1.0, 0.5)])
def test_closed_form_equals_the_generic_form(share, eps):
    """The closed-form attack (one input gradient, exact where the critic is affine, re-evaluated
    elsewhere) gives the generic form's losses and gradients: critic loss (target value) and the
    actor loss over several steps on one batch (the reused first-layer product)."""
    torch.manual_seed(3)
    actors = make_actors(MIXED, num_cells=(16, 16))
    critics = make_critics(MIXED, num_cells=(16, 16), share_params=share)
    kw = {"epsilon_opponent": eps[0], "epsilon_team": eps[1], "actor_reg": 1e-3}
    fast = M3DDPGLoss(actors, critics, closed_form=True, **kw)
    slow = M3DDPGLoss(copy.deepcopy(actors), copy.deepcopy(critics), closed_form=False, **kw)
    slow.load_state_dict(fast.state_dict())
    td = random_batch(MIXED, 64)
    opt_fast = torch.optim.SGD(fast.actor_parameters(), lr=0.5)
    opt_slow = torch.optim.SGD(slow.actor_parameters(), lr=0.5)
    fast_metas, slow_metas = [], []
    for which in ("value", "actor", "actor", "actor"):
        lf, gf, mf = _losses_and_grads(fast, td, which)
        ls, gs, ms = _losses_and_grads(slow, td, which)
        fast_metas.append(mf)
        slow_metas.append(ms)
        torch.testing.assert_close(lf, ls, rtol=1e-5, atol=1e-6)
        assert set(gf) == set(gs) and gf
        for k in gf:
            torch.testing.assert_close(gf[k], gs[k], rtol=1e-4, atol=1e-7)
        if which == "actor":  # the actors move: the next step sees new own actions on the same batch
            opt_fast.step()
            opt_slow.step()
    counts = _closed_form_counts(fast_metas)
    assert counts["samples"] == 64 * 2 * 4  # 2 groups, 4 calls: every evaluation took the closed form
    if eps[0] == 1.0:
        assert counts["recomputed"] == counts["samples"]  # large steps cross activation boundaries
    else:
        assert 0 < counts["recomputed"] < counts["samples"]  # both branches ran
    assert _closed_form_counts(slow_metas)["samples"] == 0


def test_closed_form_falls_back_for_a_critic_that_is_not_piecewise_linear():
    torch.manual_seed(4)
    actors = make_actors(MIXED, num_cells=(16, 16))
    critics = make_critics(MIXED, num_cells=(16, 16), activation_class=torch.nn.Tanh)
    fast = M3DDPGLoss(actors, critics, epsilon_opponent=EPS_OPP, epsilon_team=EPS_TEAM, closed_form=True)
    slow = M3DDPGLoss(copy.deepcopy(actors), copy.deepcopy(critics), epsilon_opponent=EPS_OPP,
                      epsilon_team=EPS_TEAM, closed_form=False)
    slow.load_state_dict(fast.state_dict())
    td = random_batch(MIXED, 16)
    (la_fast, meta_actor), (lv_fast, meta_value) = fast.loss_actor(td), fast.loss_value(td)
    torch.testing.assert_close(la_fast, slow.loss_actor(td)[0])
    torch.testing.assert_close(lv_fast, slow.loss_value(td)[0])
    assert _closed_form_counts([meta_actor, meta_value])["samples"] == 0
