"""benchmarks/throughput.py at toy size (so it cannot rot), and the maths its optimisations keep."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.data import Bounded
from torchrl.modules import MultiAgentMLP

from conftest import assert_close_f32
from torchrl_mgspa.modules.actors import FusedMultiAgentMLP, GroupSpec, make_actors
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.modules.mlp_grad import certify_affine, input_gradient, input_vjp, is_piecewise_linear, relu_pass
from torchrl_mgspa.objectives import RMAACLoss
from torchrl_mgspa.objectives.synthetic import random_batch
from torchrl_mgspa.perturbations import PerturbationSet

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "throughput.py"
MIXED = {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))), "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}


def _run(*args: str, tmp_path: Path) -> tuple[int, dict | None, str]:
    out = tmp_path / "result.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), *args, "--json", "--out", str(out)],
                          capture_output=True, text=True, timeout=240)
    lines = [ln for ln in proc.stdout.strip().splitlines() if ln.startswith("{")]
    result = json.loads(lines[-1]) if lines else None
    if result is not None:
        assert json.loads(out.read_text()) == result  # --out holds the same record
    return proc.returncode, result, proc.stderr


def _check_split(r: dict) -> None:
    split, wall = r["split_s"], r["wall_s"]
    assert all(v >= 0 for k, v in split.items() if k != "other_s"), split
    # The parts are timed without overlap inside the run, so they add up to the wall time; the
    # rest ("other": the loop's own code) is small even at toy size. The benchmark's own buffer
    # prefault is a part of the run's time but not of the training wall time the rates use.
    assert sum(split.values()) == pytest.approx(r["wall_incl_prefault_s"], rel=1e-6)
    assert wall == pytest.approx(r["wall_incl_prefault_s"] - split["prefault_s"], rel=1e-9)
    assert split["prefault_s"] > 0
    assert -0.01 * wall <= split["other_s"] <= 0.35 * wall, split
    assert split["env_with_policy_s"] > 0 and split["gradient_s"] > 0 and split["buffer_s"] > 0


def test_w1_toy_run_counts_frames_and_splits_the_time(tmp_path):
    rc, r, err = _run("--workload", "W1", "--algo", "maddpg", "--frames", "3000", "--batch-size", "64",
                      "--buffer-size", "5000", "--alone-fraction", "0.5", "--alone-method", "after", tmp_path=tmp_path)
    assert rc == 0, err[-3000:]
    # 60 VMAS envs x 25 steps = 1500 frames per batch; one update round per 100 frames, no warm-up.
    assert (r["frames"], r["episodes"], r["update_rounds"]) == (3000, 120, 30)
    assert r["optimizer_steps"] == 60  # one critic + one actor step per round
    assert r["frames_per_s"] == pytest.approx(r["frames"] / r["wall_s"])
    assert r["gradient_steps_per_s"] == pytest.approx(r["update_rounds"] / r["wall_s"])
    assert r["frames_per_s"] > 0 and r["gradient_steps_per_s"] > 0
    assert isinstance(r["final_mean_episode_reward"], float)
    _check_split(r)
    alone = r["parts_alone"]
    # The alone sampling reads a buffer as full as the run's was on average: (1500 + 3000) / 2.
    assert alone["buffer_fill_target"] == 2250 and alone["buffer_fill"] >= 2250
    assert alone["sum_s"] == pytest.approx(sum(alone["parts_s"].values()))
    assert all(v > 0 for v in alone["parts_s"].values())
    assert r["loop_overhead"] == pytest.approx(r["wall_s"] / alone["sum_s"] - 1)
    mem = r["memory"]
    # Known in advance: bytes per stored transition x capacity is exactly what the storage holds.
    assert mem["predicted_buffer_bytes"] == mem["bytes_per_transition"] * 5000 == mem["allocated_buffer_bytes"]
    assert mem["peak_rss_bytes"] > mem["allocated_buffer_bytes"]
    assert r["config"]["critic_steps"] == 1 and r["config"]["iterations"] == 1
    assert r["config"]["frames_per_update"] == 100 and r["config"]["warmup_frames"] == 0


def test_interleaved_parts_alone_leave_the_run_training_as_a_plain_run(tmp_path):
    """--alone-method interleaved (the default): blocks of the parts alone between the run's batches,
    kept out of its wall time; the run's random streams are untouched, so it ends with exactly the
    reward of a run without them."""
    common = ("--workload", "W1", "--algo", "maddpg", "--frames", "4500", "--batch-size", "64", "--buffer-size", "5000")
    rc, r, err = _run(*common, "--alone-fraction", "0.5", tmp_path=tmp_path)
    assert rc == 0, err[-3000:]
    _check_split(r)
    alone = r["parts_alone"]
    # Half of each batch's work after it (none after the last): after the 1st batch 7 of its 15
    # rounds (7.5 due), after the 2nd a collector batch and 8 rounds (the half batch and half round carried over).
    assert alone["method"] == "interleaved" and alone["blocks"] == 2
    assert (alone["batches_measured"], alone["rounds_measured"]) == (1, 15)
    assert all(v > 0 for v in alone["parts_s"].values())
    assert alone["sum_s"] == pytest.approx(sum(alone["parts_s"].values()))
    assert r["loop_overhead"] == pytest.approx(r["wall_s"] / alone["sum_s"] - 1)
    assert alone["excluded_s"] > 0
    assert r["memory"]["peak_includes_parts_alone"] and r["memory"]["parts_alone_buffer_bytes"] > 0
    (tmp_path / "plain").mkdir()
    rc, plain, err = _run(*common, "--alone-fraction", "0", tmp_path=tmp_path / "plain")
    assert rc == 0, err[-3000:]
    assert plain["parts_alone"] is None
    assert r["final_mean_episode_reward"] == plain["final_mean_episode_reward"]
    assert r["update_rounds"] == plain["update_rounds"] == 45


def test_w3_toy_run_rmaac_simultaneous(tmp_path):
    # mpe2, 4 envs: a batch is 100 frames = one round of 1 critic + 20 actor + 20 state-adversary steps.
    rc, r, err = _run("--workload", "W3", "--algo", "rmaac", "--adversary-update", "simultaneous",
                      "--frames", "400", "--warmup-frames", "200", "--batch-size", "32", "--buffer-size", "1000",
                      "--alone-fraction", "0", tmp_path=tmp_path)
    assert rc == 0, err[-3000:]
    # openai/maddpg's schedule (the Trainer's): rounds at frames 200, 300 and 400, none made up for the warm-up.
    assert (r["frames"], r["episodes"], r["update_rounds"]) == (400, 16, 3)
    assert r["optimizer_steps"] == 3 * (1 + 2 * 20)
    assert r["adversary_update"] == "simultaneous" and r["parts_alone"] is None
    _check_split(r)


@pytest.mark.parametrize("args, needle", [
    (("--workload", "W1", "--frames", "100"), "frames must be an integer >= 1500"),
    (("--workload", "W9"), "invalid choice"),
    (("--workload", "W1", "--alone-fraction", "2"), "--alone-fraction"),
])
def test_bad_input_is_refused(tmp_path, args, needle):
    rc, r, err = _run(*args, tmp_path=tmp_path)
    assert rc == 2 and r is None
    assert needle in err


# ---------------------------------------------------------------- the optimisations keep the maths
@pytest.mark.parametrize("shared_rows", [False, True])
def test_fused_multiagent_mlp_equals_torchrl_vmap(shared_rows):
    kw = dict(n_agent_inputs=7, n_agent_outputs=3, n_agents=4, centralized=False, share_params=False,
              depth=2, num_cells=[16, 16], activation_class=torch.nn.ReLU)
    fused, ref = FusedMultiAgentMLP(**kw), MultiAgentMLP(**kw)
    ref.params.data.update_(fused.params.data)
    x = torch.randn(5, 6, 1 if shared_rows else 4, 7)
    x = x.expand(5, 6, 4, 7) if shared_rows else x  # a stride-0 agent dim takes the single-matmul path
    x = x.clone().requires_grad_(True) if not shared_rows else x
    y, y_ref = fused(x), ref(x)
    torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-6)
    g = torch.autograd.grad(y.square().sum(), list(fused.params.values(True, True)))
    g_ref = torch.autograd.grad(y_ref.square().sum(), list(ref.params.values(True, True)))
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_critic_refuses_an_activation_the_batched_layers_cannot_apply():
    with pytest.raises(ValueError, match="elementwise torch.nn activation"):
        make_critics(MIXED, num_cells=(8,), activation_class=torch.nn.PReLU)  # (it has parameters)


@pytest.mark.parametrize("reg", [True, False])
@pytest.mark.parametrize("actor_reg, activation", [(1e-3, torch.nn.ReLU), (0.5, torch.nn.ReLU), (0.5, torch.nn.ELU)])
def test_rmaac_joint_step_gives_each_loss_its_own_gradient(reg, actor_reg, activation):
    # actor_reg=0.5 makes the regulariser's would-be share of ω's gradient large: the joint step
    # must keep it out (the sequential adversary loss has no regulariser). ReLU actors take the
    # hand-written correction, ELU actors (no hand-written derivative) torch.autograd.grad's.
    advs = {g: StateAdversary(PerturbationSet(0.5), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim)
            for g, s in MIXED.items()}
    loss = RMAACLoss(make_actors(MIXED, num_cells=(16, 16), activation_class=activation),
                     make_critics(MIXED, with_perturbation=True, num_cells=(16, 16)), advs, reg=reg,
                     actor_reg=actor_reg)
    batch = random_batch(MIXED, 32)
    actor_p, adv_p, critic_p = loss.actor_parameters(), loss.adversary_parameters(), loss.critic_parameters()
    la, _ = loss.loss_actor(batch)
    g_actor = torch.autograd.grad(la, actor_p)
    lb, _ = loss.loss_adversary(batch)
    g_adv = torch.autograd.grad(lb, adv_p)
    joint_actor, joint_meta = loss.loss_actor_and_adversary(batch)
    joint_actor.backward()
    torch.testing.assert_close(joint_actor.detach(), la.detach())
    torch.testing.assert_close(joint_meta["loss_adversary"], lb.detach())
    for g, p in zip(g_actor, actor_p):
        torch.testing.assert_close(p.grad, g)
    for g, p in zip(g_adv, adv_p):
        torch.testing.assert_close(p.grad, g)  # +q's gradient although backward ran on -q
    assert all(p.grad is None for p in critic_p)  # the critic is not trained by either


def test_detached_critic_context_restores_requires_grad():
    from torchrl_mgspa.objectives import MADDPGLoss

    actors, critics = make_actors(MIXED, num_cells=(8,)), make_critics(MIXED, state_key="observation", num_cells=(8,))
    loss = MADDPGLoss(actors, critics)
    batch = random_batch(MIXED, 8)
    la, _ = loss.loss_actor(batch)
    la.backward()
    assert all(p.grad is None for p in loss.critic_parameters())
    assert all(p.requires_grad for p in loss.critic_parameters())  # the critic trains again afterwards
    assert all(p.grad is not None for p in loss.actor_parameters())


def test_round_costs_interleaves_every_algorithm(tmp_path):
    rc, r, err = _run("--workload", "W1", "--round-costs", "--blocks", "1", "--batch-size", "32", tmp_path=tmp_path)
    assert rc == 0, err[-3000:]
    assert set(r["algos"]) == {"maddpg", "m3ddpg", "rmaac-sequential", "rmaac-simultaneous"}
    assert (r["workload_batches"], r["workload_rounds"]) == (80, 1200)
    for a in r["algos"].values():
        assert a["round_s_median"] > 0 and a["batch_s_median"] > 0
        assert a["workload_s"] == pytest.approx(80 * a["batch_s_median"] + 1200 * a["round_s_median"])
    assert r["algos"]["maddpg"]["ratio_vs_maddpg"] == 1.0


@pytest.mark.parametrize("same", [False, True])
def test_round_costs_gives_each_round_of_a_block_its_own_minibatch(same, monkeypatch):
    """As every round of a run samples afresh, the interleaved rounds of a block take distinct
    minibatches (the same ones in every block); ``same_minibatch`` reuses one (the method before)."""
    sys.path.insert(0, str(SCRIPT.parent))
    import throughput

    from torchrl_mgspa.training.trainer import Trainer

    seen: dict[int, list[int]] = {}
    real = Trainer._gradient_round
    monkeypatch.setattr(throughput, "ALGO_VARIANTS", [("maddpg", "simultaneous")])
    monkeypatch.setattr(Trainer, "_gradient_round", lambda self, batch: (seen.setdefault(id(self), []).append(id(batch)),
                                                                         real(self, batch))[1])
    r = throughput.round_costs("W1", blocks=2, rounds_per_block=3, batch_size=32, same_minibatch=same)
    assert r["same_minibatch"] is same
    (ids,) = seen.values()
    warm, first, second = ids[0], ids[1:4], ids[4:7]
    assert first == second and warm == first[0]  # the same minibatches in every block
    assert len(set(first)) == (1 if same else 3)


def test_profile_mode_prints_the_hot_path():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--workload", "W1", "--algo", "maddpg", "--profile", "actor",
                           "--batch-size", "32"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "function calls" in proc.stdout and "run_backward" in proc.stdout
    collect = subprocess.run([sys.executable, str(SCRIPT), "--workload", "W1", "--algo", "maddpg", "--profile", "collect",
                              "--batch-size", "32"], capture_output=True, text=True, timeout=240)
    assert collect.returncode == 0, collect.stderr[-3000:]
    assert "function calls" in collect.stdout and "vmas" in collect.stdout  # the env stepping is in the table
    bad = subprocess.run([sys.executable, str(SCRIPT), "--workload", "W1", "--algo", "maddpg", "--profile", "adversary",
                          "--batch-size", "32"], capture_output=True, text=True, timeout=240)
    assert bad.returncode == 2 and "needs an algorithm with that loss" in bad.stderr


@pytest.mark.numerics
def test_shared_params_identical_rows_are_evaluated_once_with_the_same_values_and_gradients():
    from torchrl.modules import MultiAgentMLP

    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    torch.manual_seed(0)
    net = FusedMultiAgentMLP(n_agent_inputs=7, n_agent_outputs=1, n_agents=3, centralized=False,
                             share_params=True, depth=2, num_cells=16)
    row = torch.randn(5, 7, requires_grad=True)
    seen = []
    inner = net.from_first_layer
    net.from_first_layer = lambda pre: (seen.append(tuple(pre.shape)), inner(pre))[1]
    fast = net(row.unsqueeze(-2).expand(5, 3, 7))  # stride 0: one row
    rows = net(row.unsqueeze(-2).repeat(1, 3, 1))  # materialised copies: every row
    del net.from_first_layer
    slow = MultiAgentMLP.forward(net, row.unsqueeze(-2).repeat(1, 3, 1))  # torchrl's own shared path
    assert seen == [(1, 5, 16), (3, 5, 16)]  # the identical rows were evaluated once (agent-major)
    assert fast.shape == slow.shape == rows.shape == (5, 3, 1)
    assert torch.allclose(fast, slow, atol=1e-6) and torch.allclose(rows, slow, atol=1e-6)
    g_fast = torch.autograd.grad((fast * torch.arange(1.0, 4.0).view(1, 3, 1)).sum(), [row, *net.parameters()])
    g_slow = torch.autograd.grad((slow * torch.arange(1.0, 4.0).view(1, 3, 1)).sum(), [row, *net.parameters()])
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(g_fast, g_slow))


@pytest.mark.numerics
def test_target_module_copies_follow_soft_update_load_and_a_conversion():
    """The losses call target networks through copies of the modules holding the target tensors
    (built with the loss) instead of swapping them in with ``to_module`` each call; they must always
    compute what the swap computes."""
    from torchrl.data import Bounded

    from torchrl_mgspa.modules.actors import GroupSpec, make_actors
    from torchrl_mgspa.modules.critics import make_critics
    from torchrl_mgspa.objectives import FlatSoftUpdate, MADDPGLoss
    from torchrl_mgspa.objectives.synthetic import random_batch

    def specs():
        return {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))), "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}

    def build(seed):
        torch.manual_seed(seed)
        return MADDPGLoss(make_actors(specs(), num_cells=(8,)), make_critics(specs(), num_cells=(8,), state_key="observation"))

    loss = build(0)
    updater = FlatSoftUpdate(loss, tau=0.5)
    batch = random_batch(specs(), 6)

    def by_swap():
        with loss.target_actor_network_params.to_module(loss.actor_network), \
                loss.target_value_network_params.to_module(loss.value_network):
            out = {}
            for g in specs():
                td = batch.select(*loss.actor_network[g].in_keys).copy()
                out[g] = loss.actor_network[g](td)[g, "action"]
            out["q"] = loss.value_network["agent"](batch.select(*loss.value_network["agent"].in_keys).copy())["agent", "state_action_value"]
            return out

    def by_copy():
        out, _ = loss._actions(loss.target_actor_network_params, batch)
        out["q"] = loss._q(loss.target_value_network_params, "agent", batch, {})
        return out

    def same():  # two paths (to_module and the module's call against the copy's): to float32 rounding
        a, b = by_swap(), by_copy()
        assert a.keys() == b.keys()
        for k in a:
            assert_close_f32(b[k], a[k], msg=k)
        return True

    assert same()
    with torch.no_grad():
        for p in loss.actor_parameters() + loss.critic_parameters():
            p.add_(torch.randn_like(p))
    before = by_copy()
    updater.step()
    # the copy saw the update: tau 0.5 of a unit-noise step moves q far beyond rounding
    assert same() and (before["q"] - by_copy()["q"]).abs().max() > 1e-3
    # and the live modules never hold target tensors (the live critic is half a step ahead)
    live_q = loss._q(loss.value_network_params, "agent", batch, {})
    assert (live_q - by_copy()["q"]).abs().max() > 1e-3
    loss.load_state_dict(build(1).state_dict())
    assert same()
    # A conversion of the loss (which may replace the target leaves): the copies follow it.
    loss.double()
    assert next(iter(loss.target_value_network_params.values(True, True))).dtype == torch.float64
    batch = batch.double()
    assert same()


@pytest.mark.numerics
@pytest.mark.parametrize("other_actions, spied", [("buffer", "joint_features"), ("policy", "static_features")])
@pytest.mark.parametrize("share", [False, True], ids=["per-agent", "shared"])
def test_frozen_critic_makes_the_fixed_first_layer_product_once_per_round(share, other_actions, spied):
    """Inside ``frozen_critic(batch)`` the actor losses on ``batch`` make the critics' fixed
    first-layer products (the buffer joint vector, or the state part) once and
    reuse them; the values and gradients equal the plain loss's. A new round (after a critic step)
    makes them again, from the changed critic."""
    from torchrl.data import Bounded

    from torchrl_mgspa.modules.actors import GroupSpec, make_actors
    from torchrl_mgspa.modules.critics import make_critics
    from torchrl_mgspa.objectives import MADDPGLoss
    from torchrl_mgspa.objectives.synthetic import random_batch

    specs = {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))), "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}
    torch.manual_seed(0)
    actors = make_actors(specs, num_cells=(16,), share_params=share)
    loss = MADDPGLoss(actors, make_critics(specs, num_cells=(16,), share_params=share, state_key="observation"),
                      other_actions=other_actions)
    calls = []
    for c in loss.value_network.values():
        inner = getattr(c, spied)
        setattr(c, spied, (lambda f: lambda *a: (calls.append(1), f(*a))[1])(inner))

    batch = random_batch(specs, 16)
    plain = loss.loss_actor(batch)[0]
    g_plain = torch.autograd.grad(loss.loss_actor(batch)[0], loss.actor_parameters())
    assert calls == []  # outside a round: the plain evaluation
    with loss.frozen_critic(batch):
        values = [loss.loss_actor(batch)[0] for _ in range(3)]
        assert len(calls) == len(specs)  # one product per critic, made at its first use
        g_round = torch.autograd.grad(loss.loss_actor(batch)[0], loss.actor_parameters())
    assert len(calls) == len(specs)
    for v in values:
        assert_close_f32(v.detach(), plain.detach())
    for a, b in zip(g_round, g_plain):
        assert_close_f32(a, b)
    # a critic optimiser step, then a new round: the products are made again, from the new critic
    opt = torch.optim.Adam(loss.critic_parameters(), lr=0.1)
    value, _ = loss.loss_value(batch)
    opt.zero_grad(); value.backward(); opt.step()
    after_plain = loss.loss_actor(batch)[0]
    with loss.frozen_critic(batch):
        after = [loss.loss_actor(batch)[0] for _ in range(2)]
    assert len(calls) == 2 * len(specs) and not torch.allclose(after[1], plain)
    for a in after:
        assert_close_f32(a.detach(), after_plain.detach())


@pytest.mark.numerics
@pytest.mark.parametrize("share", [False, True])
def test_relu_pass_gives_autograds_value_and_input_gradient_and_a_sound_affine_certificate(share):
    torch.manual_seed(5)
    net = FusedMultiAgentMLP(n_agent_inputs=12, n_agent_outputs=1, n_agents=3, centralized=False,
                             share_params=share, depth=3, num_cells=[16, 16, 8], activation_class=torch.nn.ReLU)
    assert is_piecewise_linear(net)
    x = torch.randn(40, 3, 12, requires_grad=True)
    out = net(x)
    grad, = torch.autograd.grad(out.sum(), x)
    pre = net.first_layer(x.detach())  # (n, B, H)
    relu = relu_pass(net, pre)
    torch.testing.assert_close(relu.value.transpose(0, 1), out.detach())
    cols = input_gradient(net, relu.grad_pre, 4, 12).transpose(0, 1)
    torch.testing.assert_close(cols, grad[..., 4:12])
    # Moves of norm <= r in columns 4:12: where certified, the net is exactly affine along them.
    for r, expect_some in ((1e-3, True), (3.0, False)):
        direction = torch.zeros(40, 3, 12)
        direction[..., 4:12] = torch.randn(40, 3, 8)
        delta = r * direction / direction.norm(dim=-1, keepdim=True)
        ok = certify_affine(net, relu, torch.tensor(r), 4, 12).transpose(0, 1)  # (B, n)
        moved_x = (x.detach() + delta).requires_grad_(True)
        moved = net(moved_x)
        moved_grad, = torch.autograd.grad(moved.sum(), moved_x)
        linear = out.detach() + (cols * delta[..., 4:12]).sum(-1, keepdim=True)
        torch.testing.assert_close(moved[ok], linear[ok], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(moved_grad[ok], grad[ok], atol=1e-6, rtol=1e-5)
        if expect_some:
            assert ok.float().mean() > 0.5
        else:  # large moves cross boundaries: nothing is certified, and the linear guess is wrong somewhere
            assert not ok.any()
            assert (moved - linear).abs().max() > 1e-2


@pytest.mark.numerics
def test_relu_pass_keeps_the_callers_pre_activation_and_returns_every_relus_input():
    torch.manual_seed(6)
    net = FusedMultiAgentMLP(n_agent_inputs=12, n_agent_outputs=1, n_agents=3, centralized=False,
                             share_params=False, depth=3, num_cells=[16, 16, 8], activation_class=torch.nn.ReLU)
    pre = net.first_layer(torch.randn(40, 3, 12))
    kept = pre.clone()
    relu = relu_pass(net, pre)
    assert torch.equal(pre, kept)  # the caller's: read only
    # the pre-activations by hand, for their min |z| and the activations
    zs, h = [kept], kept
    for kind, name in net.layer_plan[2::2]:
        w, b = net.params.get((name, "weight")), net.params.get((name, "bias"))
        h = torch.baddbmm(b.unsqueeze(-2), h.relu(), w.transpose(-1, -2))
        zs.append(h)
    assert relu.pre_activations[0] is pre
    # (by hand here, by relu_pass there: two paths, compared to float32 rounding)
    for z, z_pass, act in zip(zs[:-1], relu.pre_activations, relu.activations):
        assert_close_f32(z_pass, z)
        assert_close_f32(act, z.relu())
    assert_close_f32(relu.value, zs[-1])
    bare = relu_pass(net, pre, with_grad=False)
    # the same computation with one output fewer: bit for bit
    assert bare.grad_pre is None and torch.equal(bare.value, relu.value)


def test_relu_pass_refuses_a_net_that_is_not_piecewise_linear():
    net = FusedMultiAgentMLP(n_agent_inputs=4, n_agent_outputs=1, n_agents=2, centralized=False,
                             share_params=False, depth=2, num_cells=[8, 8], activation_class=torch.nn.Tanh)
    assert not is_piecewise_linear(net)
    with pytest.raises(ValueError, match="Linear/ReLU"):
        relu_pass(net, torch.zeros(2, 3, 8))


@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("act", [torch.nn.ReLU, torch.nn.Tanh])
def test_input_vjp_equals_autograd(share, act):
    torch.manual_seed(6)
    net = FusedMultiAgentMLP(n_agent_inputs=7, n_agent_outputs=4, n_agents=3, centralized=False,
                             share_params=share, depth=2, num_cells=[16, 16], activation_class=act)
    x = torch.randn(9, 3, 7, requires_grad=True)
    v = torch.randn(9, 3, 4)
    expected, = torch.autograd.grad(net(x), x, v)
    torch.testing.assert_close(input_vjp(net, x.detach(), v), expected)
    # with the forward's own activations instead of a second forward: the same values
    out, kept = net.forward_with_activations(x)
    assert kept is not None and len(kept) == 2
    torch.testing.assert_close(out, net(x))
    torch.testing.assert_close(input_vjp(net, x.detach(), v, activations=kept), expected)
    # activations that do not fit this input are not used
    torch.testing.assert_close(input_vjp(net, x.detach(), v, activations=[k[:, :1] for k in kept]), expected)


def test_input_vjp_declines_an_activation_without_a_hand_written_derivative():
    net = FusedMultiAgentMLP(n_agent_inputs=4, n_agent_outputs=2, n_agents=2, centralized=False,
                             share_params=False, depth=2, num_cells=[8, 8], activation_class=torch.nn.ELU)
    assert input_vjp(net, torch.zeros(3, 2, 4), torch.zeros(3, 2, 2)) is None
