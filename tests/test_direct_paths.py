"""The losses' direct calls of make_actors' modules compute what the tensordict-module path does.

For actors with :func:`make_actors`' layout the losses call the network and TanhModule's map
directly (``direct_actor_call``); any other actor goes through the modules. A no-op forward hook
on the actor is enough to force the module path, so every loss value and gradient is compared
between the two, and the direct path is checked to have been taken. Two paths run other kernels in
another order, so they are compared to float32 rounding (``conftest.assert_close_f32``: relative
1e-5, absolute 1e-6 of the tensor's magnitude), not bit for bit; so are a round inside
``frozen_critic`` and the plain computation. Only what replays the same computation (the
diagnostics switch, a plain round run twice) is compared bit for bit.
"""

from __future__ import annotations

import contextlib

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


def _build(algo: str, share_params: bool, *, hooked: bool = False):
    torch.manual_seed(0)
    actors = make_actors(MIXED, num_cells=(16, 16), share_params=share_params)
    if hooked:  # before the loss is built, so that its target copies have the hook too
        for a in actors.values():
            a.register_forward_hook(lambda *args: None)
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
    hooked_loss, hooked_actors = _build(algo, share_params, hooked=True)  # the same parameters (same seed)
    assert all(direct_actor_keys(a) is not None for a in actors.values())
    assert all(direct_actor_keys(a) is None for a in hooked_actors.values())
    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(1))
    calls = []
    real = common.direct_actor_call
    monkeypatch.setattr(common, "direct_actor_call", lambda actor, x, **kw: calls.append(1) or real(actor, x, **kw))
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
    monkeypatch.setattr(common, "direct_actor_call", lambda actor, x, **kw: calls.append(1) or real(actor, x, **kw))
    loss.loss_actor(td)
    assert calls  # keys renamed consistently: direct
    loss.set_keys(action_param="other_param")
    calls.clear()
    with pytest.raises(ValueError, match="pre-squash output"):
        loss.loss_actor(td)  # module path: the regulariser's key is one the actor does not write
    assert not calls


@pytest.mark.parametrize("shared_inputs", [True, False])
def test_shared_critic_on_one_joint_vector_equals_the_materialised_rows(shared_inputs):
    """A shared-parameter critic whose rows all read one joint vector (a stride-0 expand) evaluates
    it once: value and input gradients those (to float32 rounding) of the network on materialised
    copies of the rows; per-row inputs take every row."""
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
    rows = []
    rest = critic.net.from_first_layer
    critic.net.from_first_layer = lambda pre: rows.append(pre.shape[0]) or rest(pre)
    out = critic(td.clone(False)).get(critic.out_keys[0])
    assert rows == [1 if shared_inputs else n]
    ref = critic.net(critic.joint_input(td).contiguous())  # every row materialised
    assert rows[-1] == n
    assert out.shape == ref.shape == (7, n, 1)
    assert_close_f32(out, ref)  # one row evaluated once against the materialised rows: two paths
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


def _round(loss, td, frozen: bool):
    """A round's actor-side losses and gradients (three times over, on the same batch and
    parameters), inside ``loss.frozen_critic(td)`` or not."""
    ctx = loss.frozen_critic(td) if frozen else contextlib.nullcontext()
    with ctx:
        return [_losses_and_grads(loss, td) for _ in range(3)]


@pytest.mark.parametrize("algo", ["maddpg", "maddpg-policy", "m3ddpg", "m3ddpg-generic", "rmaac"])
@pytest.mark.parametrize("share_params", [False, True])
def test_frozen_critic_round_equals_the_plain_computation(algo, share_params, monkeypatch):
    """Inside ``frozen_critic`` the actor-side losses reuse the critics' first-layer products with
    the round's fixed entries, made once at their first use; every loss, gradient and target equals
    the plain computation's outside it (to float32 rounding: the first layer's sums are grouped
    differently), in every step. After it, the plain computation runs again (bit for bit: replayed)."""
    from torchrl_mgspa.modules.critics import CentralisedCritic

    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(3))
    loss, _ = _build(algo.split("-")[0], share_params)
    if algo == "maddpg-policy":
        loss.other_actions = "policy"
    if algo == "m3ddpg-generic":
        loss.closed_form = False
    made = []
    for name in ("joint_features", "static_features"):
        real = getattr(CentralisedCritic, name)
        monkeypatch.setattr(CentralisedCritic, name,
                            (lambda f, n: lambda self, *a: made.append((self.group, n)) or f(self, *a))(real, name))
    plain = _round(loss, td, frozen=False)
    n_plain = len(made)  # (M3DDPG's closed form makes its fixed part on every call outside a round)
    frozen = _round(loss, td, frozen=True)
    reused = made[n_plain:]
    assert reused, "no first-layer product was reused"
    assert len(reused) == len(set(reused)), reused  # each made once in the round
    for a, b in zip(frozen, plain):
        _assert_same_results(a, b)
    assert loss._frozen is None  # closed with its context
    again = _round(loss, td, frozen=False)
    for a, b in zip(again, plain):
        for name in a:
            if name != "targets":
                assert torch.equal(a[name][0], b[name][0]), name
                assert all(torch.equal(x, y) for x, y in zip(a[name][1], b[name][1])), name


def test_frozen_critic_is_for_its_own_batch_only_and_opens_once():
    td = random_batch(MIXED, 16, generator=torch.Generator().manual_seed(4))
    other = random_batch(MIXED, 16, generator=torch.Generator().manual_seed(5))
    loss, _ = _build("maddpg", False)
    plain = loss.loss_actor(other)[0]
    with loss.frozen_critic(td):
        loss.loss_actor(td)
        assert loss._frozen.products
        # another tensordict inside the round: the plain computation (bit for bit: the same one)
        assert torch.equal(loss.loss_actor(other)[0], plain)
        with pytest.raises(RuntimeError, match="already open"):
            with loss.frozen_critic(td):
                pass
    assert loss._frozen is None


def test_rmaac_diagnostics_off_changes_only_the_metadata():
    td = random_batch(MIXED, 32, epsilon=0.3, generator=torch.Generator().manual_seed(5))
    loss, _ = _build("rmaac", False)
    params = [p for p in loss.parameters() if p.requires_grad]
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
