"""RMAACLoss: the adversary gradient equals the paper's [∇_b q + ∇_a q·∇_s̃ π·∇_b f]·∇_ω ρ, targets, keys."""

from __future__ import annotations

import contextlib

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import SoftUpdate

from conftest import assert_close_f32
from torchrl_mgspa.modules.actors import GroupSpec, make_actors
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import RMAACLoss
from torchrl_mgspa.objectives.synthetic import random_batch
from torchrl_mgspa.perturbations import PerturbationSet

G = "agent"
SMALL = {G: GroupSpec(2, 3, Bounded(-1.0, 1.0, (2, 2)))}
MIXED = {
    "adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
    "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5))),
}
EPS = 0.5


class _Squash(nn.Module):
    def __init__(self, pset):
        super().__init__()
        self.pset = pset

    def forward(self, raw):
        return self.pset.squash(raw)


def _plain_adversaries(specs):
    """A stand-in state adversary (any module with the right keys): MultiAgentMLP then squash into B(ε)."""
    out = {}
    for g, s in specs.items():
        net = MultiAgentMLP(s.obs_dim, s.obs_dim, s.n_agents, centralized=False, share_params=False,
                            depth=1, num_cells=[8], activation_class=nn.Tanh)
        out[g] = TensorDictSequential(
            TensorDictModule(net, in_keys=[(g, "true_observation")], out_keys=[(g, "raw")]),
            TensorDictModule(_Squash(PerturbationSet(EPS)), in_keys=[(g, "raw")], out_keys=[(g, "perturbation")]),
        )
    return out


def _small(perturbation="linear", reg=True, sigma=1.0, specs=SMALL):
    actors = make_actors(specs, num_cells=(8,), activation_class=nn.Tanh)
    critics = make_critics(specs, with_perturbation=True, num_cells=(8,), activation_class=nn.Tanh)
    advs = _plain_adversaries(specs)
    # actor_reg=0: these tests check the paper's gradients of q alone (the regulariser: test_actor_reg.py)
    loss = RMAACLoss(actors, critics, advs, perturbation=perturbation, reg=reg, sigma=sigma, actor_reg=0.0).double()
    return loss, actors, critics, advs


def _own_q(critic, td, i, a_i, b_i):
    """q_i with agent i's action and perturbation replaced, everything else from td (one agent at a time)."""
    inp = td.select(*critic.in_keys).copy()
    a = inp[G, "action"].clone()
    b = inp[G, "perturbation"].clone()
    a[:, i] = a_i
    b[:, i] = b_i
    inp[G, "action"] = a
    inp[G, "perturbation"] = b
    return critic(inp)[G, "state_action_value"][:, i, 0]


def _paper_adversary_gradient(loss, actors, critics, advs, td, *, reg, noise=None):
    """[∇_b q_i + reg] · ∇_ω ρ_i from separately computed pieces (explicit Jacobian of π, ∇ of q alone)."""
    s = td[G, "true_observation"]
    B, n, d = s.shape
    b = advs[G](td.select((G, "true_observation")).copy())[G, "perturbation"]  # carries the graph to ω
    s_tilde = (s + b.detach() + (noise if noise is not None else 0.0)).requires_grad_(True)
    a = actors[G](td.select().set((G, "observation"), s_tilde))[G, "action"]
    # ∇_s̃ π per (sample, agent): rows of the Jacobian, one action component at a time (agents and
    # samples are independent, so the gradient of the sum is each one's own).
    jac = torch.stack([torch.autograd.grad(a[..., c].sum(), s_tilde, retain_graph=True)[0] for c in range(a.shape[-1])], -2)
    v_b = torch.zeros_like(b)
    for i in range(n):
        a_i = a[:, i].detach().requires_grad_(True)
        b_i = b[:, i].detach().requires_grad_(True)
        q_i = _own_q(critics[G], td, i, a_i, b_i)
        dq_da, dq_db = torch.autograd.grad(q_i.sum(), (a_i, b_i))
        v = dq_db
        if reg:
            v = v + torch.einsum("ka,kad->kd", dq_da, jac[:, i])  # ∇_b f = I for f1 and f2
        v_b[:, i] = v / B  # the loss is a batch mean
    params = [p for p in advs[G].parameters()]
    return torch.autograd.grad(b, params, grad_outputs=v_b)


def _loss_adversary_gradient(loss, td):
    params = list(loss.adversary_parameters())
    for p in params:
        p.grad = None
    la, _ = loss.loss_adversary(td)
    return torch.autograd.grad(la, params)


@pytest.mark.parametrize("reg", [True, False])
def test_adversary_gradient_is_the_papers_formula_linear(reg):
    loss, actors, critics, advs = _small(reg=reg)
    td = random_batch(SMALL, 6, dtype=torch.float64)
    got = _loss_adversary_gradient(loss, td)
    want = _paper_adversary_gradient(loss, actors, critics, advs, td, reg=reg)
    for g_, w_ in zip(got, want):
        torch.testing.assert_close(g_, w_, rtol=1e-9, atol=1e-12)


def test_adversary_gradient_is_the_papers_formula_gaussian():
    loss, actors, critics, advs = _small(perturbation="gaussian", sigma=0.3)
    td = random_batch(SMALL, 6, dtype=torch.float64)
    torch.manual_seed(7)
    got = _loss_adversary_gradient(loss, td)
    torch.manual_seed(7)
    noise = 0.3 * torch.randn(td[G, "true_observation"].shape, dtype=torch.float64)
    want = _paper_adversary_gradient(loss, actors, critics, advs, td, reg=True, noise=noise)
    for g_, w_ in zip(got, want):
        torch.testing.assert_close(g_, w_, rtol=1e-9, atol=1e-12)


def test_reg_term_matters_and_matches_finite_differences():
    loss_reg, actors, critics, advs = _small(reg=True)
    loss_noreg = RMAACLoss(actors, critics, advs, reg=False).double()
    td = random_batch(SMALL, 6, dtype=torch.float64)
    g_reg = torch.cat([g.flatten() for g in _loss_adversary_gradient(loss_reg, td)])
    g_noreg = torch.cat([g.flatten() for g in _loss_adversary_gradient(loss_noreg, td)])
    assert (g_reg - g_noreg).norm() > 0.05 * g_reg.norm()
    # Directional derivative of L_adversary(ω) = mean Σ_i q_i(s, π(s + ρ_ω(s)), ρ_ω(s)) by central differences.
    params = loss_reg.adversary_parameters()
    u = [torch.randn_like(p) for p in params]
    h = 1e-6

    def value(t):
        with torch.no_grad():
            for p, du in zip(params, u):
                p.add_(t * du)
            v = loss_reg.loss_adversary(td)[0].item()
            for p, du in zip(params, u):
                p.sub_(t * du)
        return v

    fd = (value(h) - value(-h)) / (2 * h)
    assert fd == pytest.approx(float(g_reg @ torch.cat([x.flatten() for x in u])), rel=1e-5, abs=1e-9)


def test_actor_loss_uses_the_perturbed_observation_and_trains_actors_only():
    loss, actors, critics, advs = _small()
    td = random_batch(SMALL, 5, dtype=torch.float64)
    expected = 0.0
    with torch.no_grad():
        b = advs[G](td.select((G, "true_observation")).copy())[G, "perturbation"]
        a = actors[G](td.select().set((G, "observation"), td[G, "true_observation"] + b))[G, "action"]
        for i in range(2):
            expected = expected - _own_q(critics[G], td, i, a[:, i], b[:, i]).mean()
    la, _ = loss.loss_actor(td)
    torch.testing.assert_close(la, expected)
    la.backward()
    assert all(p.grad is None for p in loss.adversary_parameters() + loss.critic_parameters())
    assert all(p.grad is not None for p in loss.actor_parameters())
    lb, _ = loss.loss_adversary(td)
    for p in loss.actor_parameters():
        p.grad = None
    lb.backward()
    assert all(p.grad is None for p in loss.actor_parameters() + loss.critic_parameters())
    assert all(p.grad is not None for p in loss.adversary_parameters())


def test_td_target_uses_target_adversaries_and_perturbed_next_state():
    loss, actors, critics, advs = _small()
    loss.make_value_estimator(gamma=0.8)
    td = random_batch(SMALL, 6, dtype=torch.float64)
    td["next", G, "terminated"][:2] = True
    td["next", G, "truncated"][2:4] = True
    nxt = td["next"]
    with torch.no_grad():
        b1 = advs[G](nxt.select((G, "true_observation")).copy())[G, "perturbation"]
        a1 = actors[G](nxt.select().set((G, "observation"), nxt[G, "true_observation"] + b1))[G, "action"]
        inp = nxt.select(*critics[G].in_keys, strict=False).copy()
        inp[G, "action"], inp[G, "perturbation"] = a1, b1
        q1 = critics[G](inp)[G, "state_action_value"]
    y = loss.value_targets(td)[G]
    r = nxt[G, "reward"]
    torch.testing.assert_close(y[:2], r[:2])
    torch.testing.assert_close(y[2:], r[2:] + 0.8 * q1[2:])


def test_all_targets_follow_soft_update_and_keys_are_checked():
    loss, _, _, _ = _small()
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(state_adversary="b")
    tau = 0.25
    updater = SoftUpdate(loss, tau=tau)
    opt = torch.optim.Adam(loss.actor_parameters() + loss.critic_parameters() + loss.adversary_parameters(), lr=0.05)
    out = loss(random_batch(SMALL, 8, dtype=torch.float64))
    (out["loss_value"] + out["loss_actor"] + out["loss_adversary"]).backward()
    opt.step()
    names = ("actor_network", "value_network", "adversary_network")
    old = {n: getattr(loss, f"target_{n}_params").data.clone() for n in names}
    updater.step()
    for n in names:
        online = getattr(loss, f"{n}_params").data
        new = getattr(loss, f"target_{n}_params").data
        assert any(not torch.allclose(old[n][k], online[k]) for k in new.keys(True, True))
        for k in new.keys(True, True):
            torch.testing.assert_close(new[k], (1 - tau) * old[n][k] + tau * online[k])


def test_renamed_perturbation_key_is_followed_and_checked():
    actors = make_actors(SMALL)
    critics = make_critics(SMALL, with_perturbation=True, perturbation_key="b")
    advs = {G: StateAdversary(PerturbationSet(EPS), group=G, n_agents=2, obs_dim=3, out_key=(G, "b"))}
    td = random_batch(SMALL, 4)
    td[G, "b"] = td[G, "perturbation"]
    loss = RMAACLoss(actors, critics, advs)
    with pytest.raises(ValueError, match="perturbation"):
        loss(td)  # default key "perturbation": the modules do not fit
    loss.set_keys(perturbation="b")
    out = loss(td)
    assert torch.isfinite(out["loss_adversary"])


def test_mixed_groups_with_state_adversary_modules():
    advs = {g: StateAdversary(PerturbationSet(EPS), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim, exploration_sigma=0.3)
            for g, s in MIXED.items()}
    loss = RMAACLoss(make_actors(MIXED), make_critics(MIXED, with_perturbation=True), advs, perturbation="gaussian", sigma=0.5)
    td = random_batch(MIXED, 8)
    out = loss(td)
    for name in ("loss_value", "loss_actor", "loss_adversary"):
        assert torch.isfinite(out[name])
    # Inside the loss the state adversaries are deterministic (no exploration noise) and stay in B(ε).
    b1 = loss._perturbations(loss.adversary_network_params, td)
    b2 = loss._perturbations(loss.adversary_network_params, td)
    for g in MIXED:
        torch.testing.assert_close(b1[g], b2[g])
        assert (b1[g].abs() <= EPS).all()
    out["loss_adversary"].backward()
    assert all(p.grad is not None for p in loss.adversary_parameters())


def test_bad_arguments_are_rejected():
    actors = make_actors(SMALL)
    critics = make_critics(SMALL, with_perturbation=True)
    advs = _plain_adversaries(SMALL)
    with pytest.raises(ValueError, match="perturbation must be one of"):
        RMAACLoss(actors, critics, advs, perturbation="laplace")
    with pytest.raises(ValueError, match="sigma"):
        RMAACLoss(actors, critics, advs, perturbation="gaussian", sigma=-1.0)
    with pytest.raises(ValueError, match="state adversary"):
        RMAACLoss(actors, critics, {})
    # Critics without b are the q(s, a) ablation (tests/test_rmaac_qsa.py), but not with reg=False:
    # the state adversaries would get no gradient at all.
    loss = RMAACLoss(actors, make_critics(SMALL), advs, reg=False)
    with pytest.raises(ValueError, match="perturbation"):
        loss(random_batch(SMALL, 2))


def test_history_dependent_actor_gets_its_newest_frame_recomputed():
    h, d = 3, SMALL[G].obs_dim
    hist_specs = {G: GroupSpec(2, h * d, SMALL[G].action_spec)}
    actors = make_actors(hist_specs, num_cells=(8,), obs_key="observation_history")
    critics = make_critics(SMALL, with_perturbation=True, num_cells=(8,))
    advs = _plain_adversaries(SMALL)
    loss = RMAACLoss(actors, critics, advs, actor_reg=0.0).double()
    td = random_batch(SMALL, 5, dtype=torch.float64)
    td[G, "observation_history"] = torch.randn(5, 2, h * d, dtype=torch.float64)
    td["next", G, "observation_history"] = torch.randn(5, 2, h * d, dtype=torch.float64)
    with torch.no_grad():
        b = advs[G](td.select((G, "true_observation")).copy())[G, "perturbation"]
        hist = torch.cat([td[G, "observation_history"][..., :-d], td[G, "true_observation"] + b], -1)
        a = actors[G](td.select().set((G, "observation_history"), hist))[G, "action"]
        expected = -sum(_own_q(critics[G], td, i, a[:, i], b[:, i]).mean() for i in range(2))
    torch.testing.assert_close(loss.loss_actor(td)[0], expected)
    # The adversary's gradient reaches it through the newest frame.
    lb, _ = loss.loss_adversary(td)
    lb.backward()
    assert all(p.grad is not None for p in loss.adversary_parameters())


@pytest.mark.numerics
def test_in_keys_leave_out_what_rmaac_recomputes_and_losses_do_not_need_it():
    """s̃ at s and s', and b and the actions at s', are recomputed by the loss: they are not among
    its in_keys (a replay buffer need not store them), and the losses are the same without them."""
    torch.manual_seed(0)
    advs = {g: StateAdversary(PerturbationSet(EPS), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim)
            for g, s in MIXED.items()}
    loss = RMAACLoss(make_actors(MIXED), make_critics(MIXED, with_perturbation=True), advs, actor_reg=0.5)
    keys = set(loss.in_keys)
    for g in MIXED:
        for gone in ((g, "observation"), ("next", g, "observation"), ("next", g, "perturbation"), ("next", g, "action")):
            assert gone not in keys, gone
        for kept in ((g, "true_observation"), ("next", g, "true_observation"), (g, "perturbation"), (g, "action"),
                     ("next", g, "reward")):
            assert kept in keys, kept
    td = random_batch(MIXED, 16, epsilon=EPS, generator=torch.Generator().manual_seed(2))
    full = loss(td.clone())
    lean = loss(td.select(*keys, strict=False))
    for name in ("loss_value", "loss_actor", "loss_adversary"):
        # the second call may reuse the critics' cached first-layer products (another path): to float32 rounding
        assert_close_f32(lean[name], full[name], msg=name)
    # a critic that reads the observation itself keeps it
    critics = make_critics(MIXED, with_perturbation=True, state_key="observation")
    own = RMAACLoss(make_actors(MIXED), critics, advs)
    assert ("agent", "observation") in own.in_keys and ("next", "agent", "observation") in own.in_keys


@pytest.mark.parametrize("joint", [True, False])
def test_rmaac_with_b_zero_is_maddpg(joint):
    """With every b ≡ 0 and critics that ignore b, RMAAC's losses and gradients are MADDPG's.

    The mechanics RMAAC adds (b in the critic, s̃ = f(s, ρ(s)) recomputed, the joint step's gradient
    reversal and its regulariser correction) must cost nothing where the perturbation is zero: the
    critic, actor and TD-target computations are MADDPG's. Regulariser on, as the trainer runs it.
    """
    from torchrl_mgspa.modules.adversary import StateAdversary
    from torchrl_mgspa.objectives import MADDPGLoss

    torch.manual_seed(0)
    specs = MIXED
    actors = make_actors(specs, num_cells=(16, 16))
    critics = make_critics(specs, num_cells=(16, 16))
    ma = MADDPGLoss(actors, critics, actor_reg=1e-3).double()
    rm_actors = make_actors(specs, num_cells=(16, 16))
    rm_critics = make_critics(specs, with_perturbation=True, num_cells=(16, 16))
    advs = {g: StateAdversary(PerturbationSet(EPS), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim, num_cells=(8,))
            for g, s in specs.items()}
    with torch.no_grad():
        for g in specs:
            rm_actors[g].load_state_dict(actors[g].state_dict())
            for (name, p), q in zip(rm_critics[g].named_parameters(), critics[g].parameters()):
                if name.endswith("0.weight"):  # [states | actions | b]: MADDPG's columns, then zeros for b
                    p.zero_()[..., :q.shape[-1]] = q
                else:
                    p.copy_(q)
            last = [p for p in advs[g].parameters()][-2:]  # the output layer: b = squash(0) = 0
            for p in last:
                p.zero_()
    rm = RMAACLoss(rm_actors, rm_critics, advs, perturbation="linear", actor_reg=1e-3).double()
    for loss in (ma, rm):
        loss.make_value_estimator(gamma=0.95)
    td = random_batch(specs, 64, epsilon=EPS, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    for g in specs:
        for pre in ((), ("next",)):
            td.set((*pre, g, "observation"), td.get((*pre, g, "true_observation")))
        td.set((g, "perturbation"), torch.zeros_like(td.get((g, "perturbation"))))

    def grads(value, params):
        return torch.autograd.grad(value, params, allow_unused=True)

    v_ma, _ = ma.loss_value(td)
    v_rm, _ = rm.loss_value(td)
    torch.testing.assert_close(v_rm, v_ma)
    g_ma = grads(v_ma, list(ma.critic_parameters()))
    g_rm = grads(v_rm, list(rm.critic_parameters()))
    for a, b in zip(g_ma, g_rm):
        torch.testing.assert_close(b[..., :a.shape[-1]], a)  # (the b columns' gradient is b times something: 0)
    # outside and inside the trainer's frozen-critic round (its first-layer reuse)
    for frozen in (False, True):
        with ma.frozen_critic(td) if frozen else contextlib.nullcontext():
            a_ma, _ = ma.loss_actor(td)
        with rm.frozen_critic(td) if frozen else contextlib.nullcontext():
            a_rm, _ = rm.loss_actor_and_adversary(td) if joint else rm.loss_actor(td)
        torch.testing.assert_close(a_rm, a_ma)
        for a, b in zip(grads(a_ma, list(ma.actor_parameters())), grads(a_rm, list(rm.actor_parameters()))):
            torch.testing.assert_close(b, a)
