"""The three losses follow torchrl's loss conventions: nested keys in set_keys, out_keys, (loss, metadata),
no state kept by a call, per-sample priorities for prioritized replay, reduction=, the value
estimator object, and missing entries named as missing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, TensorDictPrioritizedReplayBuffer

from torchrl_mgspa.modules.actors import GroupSpec, make_actors
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import M3DDPGLoss, MADDPGLoss, RMAACLoss
from torchrl_mgspa.objectives.common import MissingEntryError
from torchrl_mgspa.objectives.synthetic import random_batch
from torchrl_mgspa.perturbations import PerturbationSet

MIXED = {
    "adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
    "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5))),
}
SINGLE = {"agents": GroupSpec(3, 6, Bounded(-1.0, 1.0, (3, 2)))}
KINDS = ("maddpg", "m3ddpg", "rmaac")


def _loss(kind, specs=MIXED, **kw):
    actors = make_actors(specs, num_cells=(16, 16))
    if kind == "maddpg":
        return MADDPGLoss(actors, make_critics(specs, num_cells=(16, 16)), **kw)
    if kind == "m3ddpg":
        return M3DDPGLoss(actors, make_critics(specs, num_cells=(16, 16)), epsilon_opponent=1e-2, **kw)
    advs = {g: StateAdversary(PerturbationSet(0.3), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim, num_cells=(16,))
            for g, s in specs.items()}
    return RMAACLoss(actors, make_critics(specs, num_cells=(16, 16), with_perturbation=True), advs, **kw)


# ---------------------------------------------------------------------------------------------- 1. set_keys
def test_set_keys_takes_a_groups_full_key_as_benchmarl_writes_it():
    loss = _loss("maddpg", SINGLE)
    batch = random_batch(SINGLE, 8)
    ref = loss.value_targets(batch)["agents"]
    loss.set_keys(reward=("agents", "reward"))  # BenchMARL's spelling of the default: not mangled
    assert loss.group_key("agents", "reward") == ("agents", "reward")
    torch.testing.assert_close(loss.value_targets(batch)["agents"], ref)
    batch["next", "agents", "team_reward"] = batch["next", "agents", "reward"] + 100.0
    loss.set_keys(reward=("agents", "team_reward"))
    assert ("next", "agents", "team_reward") in loss.in_keys and ("next", "agents", "reward") not in loss.in_keys
    torch.testing.assert_close(loss.value_targets(batch)["agents"] - ref, torch.full_like(ref, 100.0))


def test_a_full_key_sets_one_groups_key_and_a_leaf_every_groups():
    loss = _loss("maddpg")
    batch = random_batch(MIXED, 8)
    ref = loss.value_targets(batch)
    for g in MIXED:
        batch["next", g, "r2"] = batch["next", g, "reward"] + 10.0
    loss.set_keys(reward=("agent", "r2"))
    assert loss.group_key("adversary", "reward") == ("adversary", "reward")
    y = loss.value_targets(batch)
    torch.testing.assert_close(y["adversary"], ref["adversary"])
    torch.testing.assert_close(y["agent"] - ref["agent"], torch.full_like(ref["agent"], 10.0))
    loss.set_keys(reward="r2")  # a leaf: every group, and it replaces the group's full key
    assert loss.group_key("agent", "reward") == ("agent", "r2")
    assert loss.group_key("adversary", "reward") == ("adversary", "r2")
    loss.set_keys(reward=None)  # the default again
    assert loss.group_key("agent", "reward") == ("agent", "reward")
    torch.testing.assert_close(loss.value_targets(batch)["agent"], ref["agent"])


@pytest.mark.parametrize("value, why", [
    (("agents", "reward"), "'agents' is not a group"),
    (("next", "agent", "reward"), "under 'next' already"),
    (("info", "reward"), "'info' is not a group"),
    ("agent", "is the name of a group"),
    (("agent",), "is the name of a group"),
    (3, "a string or a tuple of strings"),
])
def test_set_keys_refuses_a_key_it_would_have_to_guess(value, why):
    loss = _loss("maddpg")
    with pytest.raises(ValueError, match=why) as err:
        loss.set_keys(done="d2", reward=value)
    msg = str(err.value)
    assert "set_keys(reward=" in msg and "['adversary', 'agent']" in msg and "leaf name" in msg
    # nothing is set by a refused call, not even its valid keys
    assert loss.group_key("agent", "done") == ("agent", "done")
    assert loss.group_key("agent", "reward") == ("agent", "reward")


def test_a_groups_full_key_reaches_rmaacs_perturbation():
    """RMAAC reads the true observation itself for s̃ = f(s, b): a group's full key moves that read
    (the critics read what their own in_keys say)."""
    loss = _loss("rmaac")
    batch = random_batch(MIXED, 8)
    batch["agent", "clean"] = batch["agent", "true_observation"] + 1.0  # at s only: the target is unchanged
    batch["next", "agent", "clean"] = batch["next", "agent", "true_observation"]
    ref_value, _ = loss.loss_value(batch)
    ref_actor, _ = loss.loss_actor(batch)
    loss.set_keys(true_observation=("agent", "clean"))
    assert ("agent", "clean") in loss.in_keys and ("adversary", "true_observation") in loss.in_keys
    value, _ = loss.loss_value(batch)
    actor, _ = loss.loss_actor(batch)
    torch.testing.assert_close(value, ref_value)
    assert not torch.allclose(actor, ref_actor)  # agent's s̃ now comes from the shifted entry


# ---------------------------------------------------------------------------------------------- 2. out_keys
@pytest.mark.parametrize("kind", KINDS)
def test_forward_returns_exactly_its_out_keys_and_select_out_keys_works(kind):
    loss = _loss(kind)
    out = loss(random_batch(MIXED, 8))
    assert sorted(map(str, out.keys(True, True))) == sorted(map(str, loss.out_keys))
    assert ("agent", "actor_value") in loss.out_keys and ("adversary", "td_error") in loss.out_keys
    loss.select_out_keys("loss_value", ("agent", "td_error"))
    out = loss(random_batch(MIXED, 8))
    assert sorted(map(str, out.keys(True, True))) == sorted(map(str, ["loss_value", ("agent", "td_error")]))
    loss.reset_out_keys()
    assert len(loss(random_batch(MIXED, 8)).keys(True, True)) == len(loss.out_keys)


# ---------------------------------------------------------------------------------------------- 3. (loss, metadata)
@pytest.mark.parametrize("kind", KINDS)
def test_every_loss_method_returns_loss_and_metadata(kind):
    loss = _loss(kind)
    batch = random_batch(MIXED, 8)
    names = [n for n in dir(type(loss)) if n.startswith("loss_") and callable(getattr(loss, n))]
    assert names == sorted({"maddpg": ["loss_actor", "loss_value"], "m3ddpg": ["loss_actor", "loss_value"],
                            "rmaac": ["loss_actor", "loss_actor_and_adversary", "loss_adversary", "loss_value"]}[kind])
    for name in names:
        result = getattr(loss, name)(batch)
        assert isinstance(result, tuple) and len(result) == 2, name
        value, meta = result
        assert isinstance(value, torch.Tensor) and value.shape == () and isinstance(meta, dict), name
    if kind == "rmaac":
        joint, meta = loss.loss_actor_and_adversary(batch)
        adv, _ = loss.loss_adversary(batch)
        torch.testing.assert_close(meta["loss_adversary"], adv.detach())


# ---------------------------------------------------------------------------------------------- 4. no side channels
#: what a call may leave on the loss: memos of values that do not depend on the batch (the layout
#: check, the in_keys) and torchrl's detached parameter cache
ALLOWED_STATE = {"_cache", "_layout_checked", "_in_keys"}


@pytest.mark.parametrize("kind", KINDS)
def test_a_call_leaves_no_results_on_the_loss(kind):
    loss = _loss(kind)

    def state():  # every attribute by identity, and the items of dict attributes (filled in place)
        return {k: (v, dict(v) if isinstance(v, dict) and k != "_modules" else None) for k, v in vars(loss).items()}

    before = state()
    batch = random_batch(MIXED, 8)
    loss(batch)
    if kind == "rmaac":
        loss.loss_actor_and_adversary(batch)
    after = state()
    changed = {k for k, (v, items) in after.items()
               if k not in before or before[k][0] is not v
               or (items is not None and (items.keys() != before[k][1].keys()
                                          or any(items[i] is not before[k][1][i] for i in items)))}
    assert changed <= ALLOWED_STATE, changed - ALLOWED_STATE
    assert not hasattr(loss, "_last_action_params") and not hasattr(loss, "closed_form_counts")


# ---------------------------------------------------------------------------------------------- 5. priority
@pytest.mark.parametrize("kind", KINDS)
def test_loss_value_writes_the_per_sample_priority(kind):
    loss = _loss(kind)
    batch = random_batch(MIXED, 12)
    loss.loss_value(batch)
    prio = batch["td_error"]
    assert prio.shape == (12,) and not prio.requires_grad
    # independently: max over groups and agents of |q_i(s, a[, b]) − y_i|
    targets = loss.value_targets(batch)
    worst = []
    for g in MIXED:
        critic = loss.value_network[g]
        with torch.no_grad():
            q = critic(batch.select(*critic.in_keys).copy())[g, "state_action_value"]
        worst.append((q - targets[g]).abs().amax((-2, -1)))
    torch.testing.assert_close(prio, torch.stack(worst, -1).amax(-1))
    loss.set_keys(priority=("priorities", "td"))
    loss.loss_value(batch)
    torch.testing.assert_close(batch["priorities", "td"], prio)


class _ArrayTree:
    """A stand-in for torchrl's C++ segment trees (sum or min over an array), used only where
    ``torchrl._torchrl`` does not load (a torchrl wheel built against another torch): the sampler
    and buffer code around it are torchrl's own."""

    def __init__(self, size: int, op) -> None:
        self.values = np.zeros(size, dtype=np.float64 if op is np.minimum else np.float32)
        if op is np.minimum:
            self.values[:] = np.inf
        self.op = op

    @staticmethod
    def _index(index):
        return np.asarray(index.cpu() if isinstance(index, torch.Tensor) else index, dtype=np.int64)

    def __getitem__(self, index):
        return self.values[self._index(index)]

    def __setitem__(self, index, value):
        value = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value
        self.values[self._index(index)] = value

    def query(self, start: int, end: int) -> float:
        part = self.values[start:end]
        return float(part.sum() if self.op is np.add else part.min())

    def scan_lower_bound(self, mass):
        mass = mass.cpu().numpy() if isinstance(mass, torch.Tensor) else np.asarray(mass)
        return np.minimum(np.searchsorted(np.cumsum(self.values), mass, side="left"), len(self.values) - 1)


@pytest.fixture
def segment_trees(monkeypatch):
    from torchrl.data.replay_buffers.samplers import prioritized

    if prioritized.SumSegmentTreeFp32 is None:
        for name, op in (("SumSegmentTreeFp32", np.add), ("SumSegmentTreeFp64", np.add),
                         ("MinSegmentTreeFp32", np.minimum), ("MinSegmentTreeFp64", np.minimum)):
            monkeypatch.setattr(prioritized, name, lambda size, op=op: _ArrayTree(size, op))


def test_prioritized_replay_buffer_gets_the_priorities(segment_trees):
    loss = _loss("maddpg")
    rb = TensorDictPrioritizedReplayBuffer(alpha=0.7, beta=0.5, storage=LazyTensorStorage(64), batch_size=16)
    rb.extend(random_batch(MIXED, 64))
    sampler = rb._sampler
    initial = torch.tensor([sampler._sum_tree[i] for i in range(64)])
    opt = torch.optim.Adam(loss.critic_parameters(), lr=1e-2)
    seen = set()
    for _ in range(4):
        sample = rb.sample()
        value, _ = loss.loss_value(sample)
        opt.zero_grad()
        value.backward()
        opt.step()
        rb.update_tensordict_priority(sample)
        index = sample["index"]
        seen.update(index.tolist())
        now = torch.tensor([sampler._sum_tree[int(i)] for i in index])
        assert torch.isfinite(now).all() and (now > 0).all()
        # the tree holds (priority + eps)^alpha: its order is the order of the written td errors
        order = sample["td_error"].argsort()
        assert (now[order].diff() >= -1e-6).all()
    after = torch.tensor([sampler._sum_tree[i] for i in sorted(seen)])
    assert not torch.allclose(after, initial[sorted(seen)])


# ---------------------------------------------------------------------------------------------- 6. reduction
@pytest.mark.parametrize("kind", KINDS)
def test_reduction_sum_and_none_agree_with_mean(kind):
    batch = random_batch(MIXED, 10)
    losses = {r: _loss(kind, reduction=r) for r in ("mean", "sum", "none")}
    for r in ("sum", "none"):
        losses[r].load_state_dict(losses["mean"].state_dict())
    names = ["loss_value", "loss_actor"] + (["loss_adversary"] if kind == "rmaac" else [])
    for name in names:
        grads = {}
        for r, loss in losses.items():
            loss.zero_grad(set_to_none=True)
            value, _ = getattr(loss, name)(batch)
            assert value.shape == ((10,) if r == "none" else ()), (name, r)
            (value.mean() if r == "none" else value / (10 if r == "sum" else 1)).backward()
            grads[r] = {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None}
        assert grads["mean"]
        for r in ("sum", "none"):
            assert grads[r].keys() == grads["mean"].keys()
            for n in grads["mean"]:
                torch.testing.assert_close(grads[r][n], grads["mean"][n], rtol=1e-4, atol=1e-6)


def test_rmaac_joint_step_follows_the_reduction_and_refuses_none():
    batch = random_batch(MIXED, 10)
    loss = _loss("rmaac", reduction="sum", actor_reg=0.5)  # a large regulariser: its correction matters
    actor_p, adv_p = loss.actor_parameters(), loss.adversary_parameters()
    la, _ = loss.loss_actor(batch)
    lb, _ = loss.loss_adversary(batch)
    expect = torch.autograd.grad(la, actor_p) + torch.autograd.grad(lb, adv_p)
    joint, _ = loss.loss_actor_and_adversary(batch)
    got = torch.autograd.grad(joint, actor_p + adv_p)
    for a, b in zip(got, expect):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="reduction 'mean' or 'sum'"):
        _loss("rmaac", reduction="none").loss_actor_and_adversary(batch)


@pytest.mark.parametrize("kind", KINDS)
def test_torchrl_keywords_are_accepted_or_refused_by_name(kind):
    loss = _loss(kind, delay_actor=True, delay_value=True, reduction="sum")
    assert loss.reduction == "sum" and loss.delay_actor and loss.delay_value
    with pytest.raises(ValueError, match=r"reduction must be one of \('mean', 'sum', 'none'\), got 'avg'"):
        _loss(kind, reduction="avg")
    for name in ("delay_actor", "delay_value"):
        with pytest.raises(ValueError, match=f"{name} must be True"):
            _loss(kind, **{name: False})


# ---------------------------------------------------------------------------------------------- 7. value estimator
def test_value_estimator_is_one_object_with_value_estimate():
    loss = _loss("maddpg")
    loss.make_value_estimator(gamma=0.9)
    batch = random_batch(MIXED, 6)
    est = loss.value_estimator
    assert hasattr(est, "value_estimate") and est.gamma == pytest.approx(0.9) and loss.gamma == pytest.approx(0.9)
    y = loss.value_targets(batch)
    q_next = {g: (y[g] - batch["next", g, "reward"]) / 0.9 for g in MIXED}  # no terminal step in the batch
    again = est.value_estimate(batch, next_value=q_next)
    for g in MIXED:
        torch.testing.assert_close(again[g], y[g])


def _lambda_return(r, q_next, done, terminated, gamma, lmbda):
    """Reference λ-return over the last batch dim (time), by its recursion, float64."""
    out = torch.empty_like(r)
    T = r.shape[1]
    for t in reversed(range(T)):
        boot = q_next[:, t]
        if t < T - 1:
            later = torch.where(done[:, t], q_next[:, t], (1 - lmbda) * q_next[:, t] + lmbda * out[:, t + 1])
        else:
            later = boot
        out[:, t] = r[:, t] + gamma * (~terminated[:, t]) * later
    return out


@pytest.mark.parametrize("value_type, lmbda", [("TDLambda", 0.7), ("TD1", 1.0)])
def test_td_lambda_over_the_time_dimension(value_type, lmbda):
    B, T, gamma = 3, 5, 0.9
    loss = _loss("maddpg").double()
    batch = random_batch(MIXED, B * T, dtype=torch.float64).reshape(B, T)
    for g in MIXED:
        batch["next", g, "done"][:, 2] = True  # an episode ends mid-slice (truncated: bootstraps)
        batch["next", g, "terminated"][0, 3] = True
        batch["next", g, "done"][0, 3] = True
    # q'(s') of every step, from TD(0) with γ = 1 on a batch without termination
    probe = batch.clone()
    for g in MIXED:
        probe["next", g, "terminated"].zero_()
    loss.make_value_estimator("TD0", gamma=1.0)
    q_next = {g: y - probe["next", g, "reward"] for g, y in loss.value_targets(probe).items()}
    kw = {"lmbda": lmbda} if value_type == "TDLambda" else {}
    loss.make_value_estimator(value_type, gamma=gamma, **kw)
    assert loss.value_estimator.value_type.name == value_type
    y = loss.value_targets(batch)
    for g in MIXED:
        nxt = batch["next", g]
        ref = _lambda_return(nxt["reward"], q_next[g], nxt["done"], nxt["terminated"], gamma, lmbda)
        torch.testing.assert_close(y[g], ref)
    with pytest.raises(ValueError, match="last batch dimension as time"):
        loss.loss_value(random_batch(MIXED, 4, dtype=torch.float64))


@pytest.mark.parametrize("value_type, why", [("GAE", "state value"), ("VTrace", "log-probabilities"),
                                             ("MAGAE", "state value"), ("TD2", "ValueEstimators member")])
def test_value_types_that_do_not_fit_are_refused_with_the_reason(value_type, why):
    loss = _loss("maddpg")
    with pytest.raises(ValueError, match=why):
        loss.make_value_estimator(value_type)


# ---------------------------------------------------------------------------------------------- 8. missing keys
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("key", [("next", "agent", "true_observation"), ("agent", "true_observation"),
                                 ("agent", "action"), ("next", "agent", "reward"), ("adversary", "observation")])
def test_a_missing_entry_is_named_as_missing(kind, key):
    if kind == "rmaac" and key == ("adversary", "observation"):
        pytest.skip("RMAAC recomputes the observation s̃ = f(s, ρ(s)) and does not read it")
    loss = _loss(kind)
    batch = random_batch(MIXED, 4)
    del batch[key]
    with pytest.raises(KeyError) as err:
        loss(batch)
    assert isinstance(err.value, MissingEntryError)
    assert err.value.key == key and repr(key) in str(err.value)
    if key[-1] == "true_observation":
        assert "StatePerturbation" in str(err.value)


def test_missing_done_flags_name_both_places():
    loss = _loss("maddpg")
    batch = random_batch(MIXED, 4)
    del batch["next", "agent", "done"]
    with pytest.raises(KeyError, match=r"\('next', 'agent', 'done'\).*root flag \('next', 'done'\)"):
        loss.loss_value(batch)


def test_plain_vmas_rollout_names_the_missing_true_observation():
    pytest.importorskip("vmas")
    from torchrl.envs.libs.vmas import VmasEnv

    env = VmasEnv("navigation", num_envs=2, n_agents=2, max_steps=3)
    td = env.rollout(3, break_when_any_done=False).reshape(-1)
    loss = MADDPGLoss(make_actors(env), make_critics(env))
    with pytest.raises(KeyError, match=r"no entry \('next', 'agents', 'true_observation'\).*StatePerturbation"):
        loss(td)
    # the hint's other way: critics on the observation the env writes
    loss = MADDPGLoss(make_actors(env), make_critics(env, state_key="observation"))
    out = loss(td)
    assert torch.isfinite(out["loss_value"]) and td["td_error"].shape == (6,)
    assert isinstance(out, TensorDict)
