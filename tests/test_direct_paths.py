"""The losses' direct calls of make_actors' modules compute what the tensordict-module path does.

For actors with :func:`make_actors`' layout the losses call the network and TanhModule's map
directly (``direct_actor_call``); any other actor goes through the modules. A no-op forward hook
on the actor is enough to force the module path, so every loss value and gradient is compared
between the two, and the direct path is checked to have been taken. Two paths run other kernels in
another order, so they are compared to float32 rounding (``conftest.assert_close_f32``: relative
1e-5, absolute 1e-6 of the tensor's magnitude), not bit for bit; only the diagnostics switch, which
replays the same computation, is compared bit for bit.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Bounded

import torchrl_mgspa.objectives.common as common
from conftest import assert_close_f32
from torchrl_mgspa.modules.actors import GroupSpec, direct_actor_keys, make_actors
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import M3DDPGLoss, MADDPGLoss, RMAACLoss
from torchrl_mgspa.objectives.synthetic import random_batch
from torchrl_mgspa.perturbations import PerturbationSet

pytestmark = pytest.mark.numerics  # run again under ATEN_CPU_CAPABILITY=default by .ci/run

MIXED = {
    "adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
    "agent": GroupSpec(2, 10, Bounded(-1.0, 1.0, (2, 2))),
}


def _build(algo: str, share_params: bool):
    torch.manual_seed(0)
    actors = make_actors(MIXED, num_cells=(16, 16), share_params=share_params)
    if algo == "rmaac":
        critics = make_critics(MIXED, num_cells=(16, 16), with_perturbation=True)
        advs = {g: StateAdversary(PerturbationSet(0.3), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim)
                for g, s in MIXED.items()}
        return RMAACLoss(actors, critics, advs, actor_reg=0.5), actors
    critics = make_critics(MIXED, num_cells=(16, 16))
    if algo == "m3ddpg":
        return M3DDPGLoss(actors, critics, epsilon_opponent=0.1, epsilon_team=0.01, actor_reg=0.5), actors
    return MADDPGLoss(actors, critics, actor_reg=0.5), actors


def _losses_and_grads(loss, td):
    out = {}
    names = ["loss_value", "loss_actor"]
    value, _ = loss.loss_value(td)
    actor, _ = loss.loss_actor(td)
    terms = [value, actor]
    if isinstance(loss, RMAACLoss):
        adv, _ = loss.loss_adversary(td)
        joint, _ = loss.loss_actor_and_adversary(td)
        terms += [adv, joint]
        names += ["loss_adversary", "joint"]
    params = [p for p in loss.parameters() if p.requires_grad]
    for name, term in zip(names, terms):
        grads = torch.autograd.grad(term, params, allow_unused=True, retain_graph=True)
        out[name] = (term.detach(), [g for g in grads if g is not None])
    out["targets"] = loss.value_targets(td)
    return out


def _assert_same_results(direct, modules):
    """Every loss value, gradient and TD target of two _losses_and_grads results of two code paths
    equal to float32 rounding (a wrong sign, a missing term or another input fails it)."""
    for name in direct:
        if name == "targets":
            for g in MIXED:
                assert_close_f32(direct[name][g], modules[name][g], msg=(name, g))
            continue
        (v1, g1), (v2, g2) = direct[name], modules[name]
        assert_close_f32(v1, v2, msg=name)
        assert len(g1) == len(g2), name
        for i, (a, b) in enumerate(zip(g1, g2)):
            assert_close_f32(a, b, msg=(name, i))


@pytest.mark.parametrize("algo", ["maddpg", "m3ddpg", "rmaac"])
@pytest.mark.parametrize("share_params", [False, True])
def test_direct_actor_path_equals_the_module_path(algo, share_params, monkeypatch):
    loss, actors = _build(algo, share_params)
    hooked_loss, hooked_actors = _build(algo, share_params)  # the same parameters (same seed)
    for a in hooked_actors.values():  # before the first call, so the loss's target copies have it too
        a.register_forward_hook(lambda *args: None)
    assert all(direct_actor_keys(a) is not None for a in actors.values())
    assert all(direct_actor_keys(a) is None for a in hooked_actors.values())
    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(1))
    calls = []
    real = common.direct_actor_call
    monkeypatch.setattr(common, "direct_actor_call", lambda actor, x: calls.append(1) or real(actor, x))
    direct = _losses_and_grads(loss, td)
    assert calls, "the direct path was not taken"
    n_direct = len(calls)
    modules = _losses_and_grads(hooked_loss, td)
    assert len(calls) == n_direct, "a hooked actor must go through its modules"
    _assert_same_results(direct, modules)


def test_renamed_action_key_takes_the_module_path(monkeypatch):
    """A loss whose action key is not the actor's output key must not read the actor's output
    under another name: the direct path is only used when the keys agree."""
    actors = make_actors(MIXED, num_cells=(8,), action_key="act")
    critics = make_critics(MIXED, num_cells=(8,), action_key="act")
    loss = MADDPGLoss(actors, critics, actor_reg=0.5)
    loss.set_keys(action="act", action_param="act_param")
    td = random_batch(MIXED, 8)
    for g in MIXED:
        td[g, "act"] = td[g, "action"]
    calls = []
    real = common.direct_actor_call
    monkeypatch.setattr(common, "direct_actor_call", lambda actor, x: calls.append(1) or real(actor, x))
    loss.loss_actor(td)
    assert calls  # keys renamed consistently: direct
    loss.set_keys(action_param="other_param")
    calls.clear()
    with pytest.raises(ValueError, match="pre-squash output"):
        loss.loss_actor(td)  # module path: the regulariser's key is one the actor does not write
    assert not calls


@pytest.mark.parametrize("shared_inputs", [True, False])
def test_shared_critic_on_one_joint_vector_equals_the_expanded_input(shared_inputs):
    """A shared-parameter critic whose rows all read one joint vector evaluates it once
    (``CentralisedCritic.forward``'s row path): value and input gradients those (to float32 rounding) of the
    network on the expanded joint input; per-row inputs keep the network's own path."""
    from tensordict import TensorDict

    torch.manual_seed(1)
    critic = make_critics(MIXED, num_cells=(16, 16), share_params=True)["agent"]
    n = 2
    td = TensorDict({}, [7])
    leaves = {}
    for key, (n_h, d) in critic.in_shapes.items():
        shape = (7, n_h, d) if shared_inputs or key != ("agent", "action") else (7, n, n_h, d)
        leaves[key] = torch.randn(shape, requires_grad=True)
        td.set(key, leaves[key])
    calls = []
    row_forward = critic.net.forward_shared_row
    critic.net.forward_shared_row = lambda row: calls.append(row.shape) or row_forward(row)
    out = critic(td.clone(False)).get(critic.out_keys[0])
    assert calls == ([torch.Size([7, critic.joint_dim])] if shared_inputs else [])
    ref = critic.net(critic.joint_input(td))
    assert out.shape == ref.shape == (7, n, 1)
    assert_close_f32(out, ref)  # one row evaluated once against the expanded input: two paths
    weights = torch.randn(7, n, 1)
    got = torch.autograd.grad((out * weights).sum(), list(leaves.values()))
    want = torch.autograd.grad((ref * weights).sum(), list(leaves.values()))
    for g, w in zip(got, want):
        assert_close_f32(g, w)


def test_direct_state_adversary_equals_the_module_path(monkeypatch):
    """RMAAC calls a plain StateAdversary's deterministic b directly; a hooked one runs through its
    module (``_run``, under DETERMINISTIC exploration): every loss, gradient and target equal (to float32
    rounding: two paths)."""
    from torchrl_mgspa.modules.adversary import StateAdversary

    loss, _ = _build("rmaac", False)
    hooked_loss, _ = _build("rmaac", False)
    for adv in hooked_loss.adversary_network.values():
        adv.register_forward_hook(lambda *args: None)
    for adv in loss.adversary_network.values():  # noise that only the module path could add
        adv.exploration_sigma.fill_(0.5)
    for adv in hooked_loss.adversary_network.values():
        adv.exploration_sigma.fill_(0.5)
    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(2))
    calls = []
    real = StateAdversary.deterministic_perturbation
    monkeypatch.setattr(StateAdversary, "deterministic_perturbation",
                        lambda self, s: calls.append(1) or real(self, s))
    direct = _losses_and_grads(loss, td)
    n_direct = len(calls)
    assert n_direct, "the direct path was not taken"
    modules = _losses_and_grads(hooked_loss, td)
    assert len(calls) == n_direct, "a hooked state adversary must go through its module"
    _assert_same_results(direct, modules)


@pytest.mark.parametrize("algo", ["maddpg", "m3ddpg", "rmaac"])
@pytest.mark.parametrize("share_params", [False, True])
def test_in_place_activations_compute_what_out_of_place_ones_do(algo, share_params, monkeypatch):
    """The fused networks overwrite their own fresh layer outputs with the ReLU (actors._activate);
    every loss, gradient and target, in a first and a second step on the same batch (the second
    reuses the critics' cached first-layer products, own slots added in place), equals what the
    out-of-place activations give (to float32 rounding: in-place and out-of-place kernels)."""
    import torchrl_mgspa.modules.actors as actors_mod

    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(3))
    in_place_loss, _ = _build(algo, share_params)
    in_place = [_losses_and_grads(in_place_loss, td) for _ in range(2)]
    calls = []
    real = actors_mod._activate
    monkeypatch.setattr(actors_mod, "_activate", lambda act, h, owned: calls.append(owned) or act(h))
    plain_loss, _ = _build(algo, share_params)
    plain = [_losses_and_grads(plain_loss, td) for _ in range(2)]
    assert any(calls), "no activation was offered to be done in place"
    assert real is not actors_mod._activate
    for a, b in zip(in_place, plain):
        _assert_same_results(a, b)


@pytest.mark.parametrize("activation", [torch.nn.ReLU, torch.nn.Tanh, torch.nn.ELU])
def test_the_callers_pre_activation_is_only_overwritten_when_handed_over(activation):
    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    net = FusedMultiAgentMLP(n_agent_inputs=6, n_agent_outputs=2, n_agents=3, centralized=False, share_params=False,
                             depth=2, num_cells=[8, 8], activation_class=activation)
    pre = torch.randn(3, 5, 8)
    kept = pre.clone()
    out = net.forward_from_first_layer(pre, agent_major=True)
    assert torch.equal(pre, kept)  # not handed over: read only (not one bit written)
    again = net.forward_from_first_layer(pre.clone(), agent_major=True, consume=True)
    assert_close_f32(again, out)  # in place against out of place: two kernels
    # the own slots added inside the batched matmul: the product plus the tensor added to, unchanged
    x = torch.randn(5, 3, 2)
    base = torch.randn(3, 5, 8)
    base_kept = base.clone()
    summed = net.first_layer_own_slots(x, 0, agent_major=True, add_to=base)
    assert torch.equal(base, base_kept)  # not one bit written
    assert_close_f32(summed, base + net.first_layer_own_slots(x, 0, agent_major=True))
    with pytest.raises(ValueError, match="agent_major=True"):
        net.first_layer_own_slots(x, 0, add_to=base)
    # inplace=True adds INTO the tensor handed over (what adding into a copy of it gives; baddbmm_
    # against baddbmm: compared to float32 rounding)
    into = base.clone()
    assert net.first_layer_own_slots(x, 0, agent_major=True, add_to=into, inplace=True) is into
    assert_close_f32(into, summed)
    with pytest.raises(ValueError, match="inplace=True"):
        net.first_layer_own_slots(x, 0, agent_major=True, inplace=True)


@pytest.mark.parametrize("share_params", [False, True])  # (the actors'; the critics are per-agent)
def test_rmaac_second_own_slot_in_place_equals_into_a_copy(share_params, monkeypatch):
    """RMAAC's critics take two own slots (action, perturbation); the second is added into the first's
    fresh sum. Two steps on one batch (the second on the cached static part) equal, to float32
    rounding, the same steps with every slot added into a copy; the cached static part is never
    written (bit for bit)."""
    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(4))
    real = FusedMultiAgentMLP.first_layer_own_slots
    seen = []

    def spy(self, x, start, *, agent_major=False, add_to=None, inplace=False):
        seen.append(inplace)
        return real(self, x, start, agent_major=agent_major, add_to=add_to, inplace=inplace)

    monkeypatch.setattr(FusedMultiAgentMLP, "first_layer_own_slots", spy)
    loss, _ = _build("rmaac", share_params)
    package = [_losses_and_grads(loss, td) for _ in range(2)]
    statics = [hit[3] for hit in loss.__dict__.get("_first_layer_cache", {}).values() if hit[3] is not None]
    kept = [s.clone() for s in statics]
    _losses_and_grads(loss, td)
    assert statics and all(torch.equal(s, k) for s, k in zip(statics, kept))
    assert any(seen)  # the (per-agent, agent-major) critics took the in-place path

    monkeypatch.setattr(FusedMultiAgentMLP, "first_layer_own_slots",
                        lambda self, x, start, *, agent_major=False, add_to=None, inplace=False:
                        real(self, x, start, agent_major=agent_major, add_to=add_to))
    copy_loss, _ = _build("rmaac", share_params)
    copies = [_losses_and_grads(copy_loss, td) for _ in range(2)]
    for a, b in zip(package, copies):
        _assert_same_results(a, b)


def test_rmaac_diagnostics_off_changes_only_the_metadata():
    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(5))
    loss, _ = _build("rmaac", False)
    params = [p for p in loss.parameters() if p.requires_grad]
    # The first call on a minibatch takes the plain path and fills the critics' first-layer cache; later
    # calls read the cache, which rounds differently on some CPUs (AMD EPYC). One call first, so both
    # calls compared below take the same path and the comparison is of the same computation.
    loss.loss_actor_and_adversary(td, diagnostics=False)
    loss.loss_adversary(td, diagnostics=False)
    results = {}
    for diagnostics in (True, False):
        joint, meta = loss.loss_actor_and_adversary(td, diagnostics=diagnostics)
        adv, adv_meta = loss.loss_adversary(td, diagnostics=diagnostics)
        grads = torch.autograd.grad(joint + adv, params, allow_unused=True)
        results[diagnostics] = (joint.detach(), adv.detach(), [g for g in grads if g is not None], meta, adv_meta)
    on, off = results[True], results[False]
    # The same computation (the switch only adds a diagnostic beside it), replayed: bit for bit.
    assert torch.equal(on[0], off[0]) and torch.equal(on[1], off[1])
    assert all(torch.equal(a, b) for a, b in zip(on[2], off[2]))
    b = loss._perturbations(loss.adversary_network_params, td)
    for g in MIXED:
        for meta_on, meta_off in ((on[3], off[3]), (on[4], off[4])):
            assert "perturbation_size" not in meta_off[g]
            # recomputed here by another route: to float32 rounding
            assert_close_f32(meta_on[g]["perturbation_size"], b[g].detach().abs().amax(-1).mean())
            assert {k: v for k, v in meta_on[g].items() if k != "perturbation_size"}.keys() == meta_off[g].keys()
