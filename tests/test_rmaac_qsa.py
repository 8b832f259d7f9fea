"""The q(s, a) RMAAC ablation (benchmark method RM1-qsa): critics that read no b.

The state adversaries' gradient is then only the path through the agent's policy,
∇_a q · ∇_s̃ π · ∇_b f · ∇_ω ρ, still a descent on q_i; every reference below is written here, from
the modules themselves, independently of the loss's own-slot / first-layer fast paths.
"""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from conftest import assert_close_f32
from torchrl_mgspa.cli import build_parser, main
from torchrl_mgspa.cli.train import config_from_args
from torchrl_mgspa.modules.actors import GroupSpec, make_actors
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import CentralisedCritic, make_critics
from torchrl_mgspa.objectives import RMAACLoss
from torchrl_mgspa.objectives.synthetic import random_batch
from torchrl_mgspa.perturbations import PerturbationSet
from torchrl_mgspa.training import TrainConfig
from torchrl_mgspa.training.build import build_components
from torchrl_mgspa.training.trainer import Trainer

MIXED = {
    "adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))),
    "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5))),
}
SMALL = {"agent": GroupSpec(2, 3, Bounded(-1.0, 1.0, (2, 2)))}
EPS = 0.5


def _adversaries(specs, share_params=False):
    return {g: StateAdversary(PerturbationSet(EPS), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim, num_cells=(16,),
                              share_params=share_params)
            for g, s in specs.items()}


def _qsa(specs=MIXED, *, share_params=False, activation=nn.ReLU, actor_reg=1e-3, perturbation="linear", sigma=1.0,
         dtype=torch.float64, seed=0):
    torch.manual_seed(seed)
    actors = make_actors(specs, num_cells=(16, 16), activation_class=activation, share_params=share_params)
    critics = make_critics(specs, with_perturbation=False, num_cells=(16, 16), share_params=share_params)
    advs = _adversaries(specs, share_params)
    loss = RMAACLoss(actors, critics, advs, perturbation=perturbation, sigma=sigma, actor_reg=actor_reg).to(dtype)
    loss.make_value_estimator(gamma=0.9)
    return loss, actors, critics, advs


def _b(advs, td):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return {g: adv(td.select(*adv.in_keys).copy())[g, "perturbation"] for g, adv in advs.items()}


def _pi(actors, g, obs):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return actors[g](TensorDict({(g, "observation"): obs}, batch_size=obs.shape[:1]))[g, "action"]


def _reference_adversary_objective(actors, critics, advs, td, noise=None):
    """Σ_g Σ_i mean_batch q_{g,i}(s, a_{-i}, π_i(f(s_i, ρ_i(s_i)))): one agent at a time, the others'
    actions from the sample, no b anywhere in the critic's input."""
    b = _b(advs, td)
    total = 0.0
    for g, critic in critics.items():
        s = td[g, "true_observation"]
        s_tilde = s + b[g] + (noise[g] if noise is not None else 0.0)
        a = _pi(actors, g, s_tilde)
        for i in range(s.shape[-2]):
            inp = td.select(*critic.in_keys).copy()
            acts = inp[g, "action"].clone()
            acts[:, i] = a[:, i]
            inp[g, "action"] = acts
            total = total + critic(inp)[g, "state_action_value"][:, i, 0].mean()
    return total


@pytest.mark.parametrize("share_params", [False, True])
@pytest.mark.parametrize("specs", [MIXED, SMALL], ids=["mixed", "small"])
def test_adversary_gradient_is_the_path_through_the_policy(specs, share_params):
    """(a) ω's gradient of loss_adversary is that of Σ_i mean q_i(s, a_{-i}, π_i(f(s_i, ρ_i(s_i)))), nonzero;
    the same outside and inside ``frozen_critic`` (the round's reused first-layer products)."""
    loss, actors, critics, advs = _qsa(specs, share_params=share_params)
    td = random_batch(specs, 24, epsilon=EPS, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    params = loss.adversary_parameters()
    want = torch.autograd.grad(_reference_adversary_objective(actors, critics, advs, td), params)
    assert torch.cat([w.flatten() for w in want]).norm() > 1e-6  # nonzero (untrained networks: small)
    la, _ = loss.loss_adversary(td)
    for g_, w_ in zip(torch.autograd.grad(la, params), want):
        torch.testing.assert_close(g_, w_, rtol=1e-7, atol=1e-10)
    with loss.frozen_critic(td):
        for _ in range(2):
            la, _ = loss.loss_adversary(td)
            got = torch.autograd.grad(la, params)
            for g_, w_ in zip(got, want):
                torch.testing.assert_close(g_, w_, rtol=1e-7, atol=1e-10)
        # the product with the buffer's joint vector was made once per group and reused
        assert set(loss._frozen.products) == {(g, "joint") for g in specs}
    # no gradient reaches the critics or the actors
    la, _ = loss.loss_adversary(td)
    la.backward()
    assert all(p.grad is None for p in loss.critic_parameters() + loss.actor_parameters())


def test_adversary_gradient_gaussian_format():
    loss, actors, critics, advs = _qsa(SMALL, perturbation="gaussian", sigma=0.3)
    td = random_batch(SMALL, 16, epsilon=EPS, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    params = loss.adversary_parameters()
    torch.manual_seed(11)
    got = torch.autograd.grad(loss.loss_adversary(td)[0], params)
    torch.manual_seed(11)
    noise = {"agent": 0.3 * torch.randn(td["agent", "true_observation"].shape, dtype=torch.float64)}
    want = torch.autograd.grad(_reference_adversary_objective(actors, critics, advs, td, noise), params)
    for g_, w_ in zip(got, want):
        torch.testing.assert_close(g_, w_, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("share_params", [False, True])
@pytest.mark.parametrize("actor_reg, activation", [(0.0, nn.ReLU), (1e-3, nn.ReLU), (0.5, nn.ReLU), (0.5, nn.ELU)])
def test_joint_step_gives_actor_and_adversary_their_own_gradients(actor_reg, activation, share_params):
    """(b) loss_actor_and_adversary: θ gets loss_actor's gradient and ω loss_adversary's (through
    s̃ → π → a → q, reversed), with the regulariser kept out of ω (ReLU actors: the hand-written
    correction; ELU: torch.autograd.grad's), on several calls on one batch (the cached paths)."""
    loss, *_ = _qsa(MIXED, share_params=share_params, activation=activation, actor_reg=actor_reg,
                    dtype=torch.float32)
    td = random_batch(MIXED, 32, epsilon=EPS, generator=torch.Generator().manual_seed(2))
    actor_p, adv_p, critic_p = loss.actor_parameters(), loss.adversary_parameters(), loss.critic_parameters()
    for _ in range(3):
        la, _ = loss.loss_actor(td)
        g_actor = torch.autograd.grad(la, actor_p)
        lb, _ = loss.loss_adversary(td)
        g_adv = torch.autograd.grad(lb, adv_p)
        for p in actor_p + adv_p + critic_p:
            p.grad = None
        joint_actor, joint_meta = loss.loss_actor_and_adversary(td)
        joint_actor.backward()
        torch.testing.assert_close(joint_actor.detach(), la.detach())
        torch.testing.assert_close(joint_meta["loss_adversary"], lb.detach())
        for g, p in zip(g_actor, actor_p):
            torch.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-6)
        for g, p in zip(g_adv, adv_p):
            torch.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-6)
        assert torch.cat([p.grad.flatten() for p in adv_p]).norm() > 0
        assert all(p.grad is None for p in critic_p)


@pytest.mark.numerics
def test_critic_and_buffer_keys_hold_no_perturbation():
    """(c) the critics read no b, the loss's in_keys (what the Trainer's buffer keeps) hold none, and
    the losses are the same on a sample without b; the TD target is r + γ q'(s', π'(f(s', ρ'(s'))))."""
    loss, actors, critics, advs = _qsa(MIXED)
    for g, critic in critics.items():
        assert not any("perturbation" in str(k) for k in critic.in_keys), critic.in_keys
    assert loss.critic_reads_perturbation() == {g: False for g in MIXED}
    keys = set(loss.in_keys)
    assert not any("perturbation" in str(k) for k in keys), keys
    for g in MIXED:
        for kept in ((g, "true_observation"), ("next", g, "true_observation"), (g, "action"), ("next", g, "reward")):
            assert kept in keys, kept
    td = random_batch(MIXED, 16, epsilon=EPS, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    lean = td.select(*keys, strict=False)
    assert ("agent", "perturbation") not in lean.keys(True)
    full_out, lean_out = loss(td.clone()), loss(lean)
    for name in ("loss_value", "loss_actor", "loss_adversary"):
        # the second call may reuse the critics' cached first-layer products (another path); float64
        # here, so float32's tolerance is generous and still far below any real difference
        assert_close_f32(lean_out[name], full_out[name], msg=name)
    joint = loss.loss_actor_and_adversary(lean)
    assert torch.isfinite(joint[0])
    # the TD target, from the modules (the targets equal the live networks at construction)
    nxt = td["next"]
    b_next = _b(advs, nxt)
    inp = nxt.select(*[k for k in critics["agent"].in_keys if k[1] == "true_observation"]).copy()
    for g in MIXED:
        inp[g, "action"] = _pi(actors, g, nxt[g, "true_observation"] + b_next[g])
    targets = loss.value_targets(td)
    with torch.no_grad():
        for g, critic in critics.items():
            want = nxt[g, "reward"] + 0.9 * critic(inp.copy())[g, "state_action_value"]
            # (rtol 1e-6: the TD0 estimator holds γ as a float32 buffer)
            torch.testing.assert_close(targets[g], want, rtol=1e-6, atol=1e-9)


def test_the_paper_critic_still_reads_b_and_default_config_builds_it():
    critics = make_critics(MIXED, with_perturbation=True)
    loss = RMAACLoss(make_actors(MIXED), critics, _adversaries(MIXED))
    assert loss.critic_reads_perturbation() == {g: True for g in MIXED}
    assert ("agent", "perturbation") in loss.in_keys
    cfg = dict(algo="rmaac", scenario="cn", hidden=8, buffer_size=100, batch_size=8)
    paper = build_components(TrainConfig(**cfg)).loss
    assert any("perturbation" in str(k) for k in paper.value_network["agent"].in_keys)
    qsa = build_components(TrainConfig(critic_perturbation=False, **cfg)).loss
    assert not any("perturbation" in str(k) for k in qsa.value_network["agent"].in_keys)
    assert not any("perturbation" in str(k) for k in qsa.in_keys)


def test_loss_refuses_reg_false_and_a_critic_reading_only_some_b():
    torch.manual_seed(0)
    loss = RMAACLoss(make_actors(MIXED), make_critics(MIXED), _adversaries(MIXED), reg=False)
    td = random_batch(MIXED, 4)
    with pytest.raises(ValueError, match="reg=False with a critic of group 'adversary' that does not read b.*no gradient"):
        loss.loss_adversary(td)
    # a critic reading one group's b but not the other's
    shapes = {**{(g, k): (s.n_agents, s.obs_dim if k == "true_observation" else s.action_dim)
                 for k in ("true_observation", "action") for g, s in MIXED.items()},
              ("agent", "perturbation"): (2, 10)}
    critics = {g: CentralisedCritic(g, shapes, n_agents=s.n_agents) for g, s in MIXED.items()}
    loss = RMAACLoss(make_actors(MIXED), critics, _adversaries(MIXED))
    with pytest.raises(ValueError, match=r"read \('adversary', 'perturbation'\)"):
        loss.loss_actor(td)


# ---------------------------------------------------------------- config, CLI, Trainer
def test_config_validation():
    """(e) bool only, refused with reg=False (no gradient) and for the baselines (naming the algo)."""
    assert TrainConfig().critic_perturbation is True
    with pytest.raises(ValueError, match="critic_perturbation must be True or False; got 0"):
        TrainConfig(critic_perturbation=0)
    with pytest.raises(ValueError, match="critic_perturbation must be True or False; got 'no'"):
        TrainConfig(critic_perturbation="no")
    with pytest.raises(ValueError, match="critic_perturbation=False with reg=False gives the state adversaries no gradient"):
        TrainConfig(critic_perturbation=False, reg=False)
    for algo in ("maddpg", "m3ddpg"):
        with pytest.raises(ValueError, match=f"critic_perturbation=False is an RMAAC option.*algo '{algo}'"):
            TrainConfig(algo=algo, critic_perturbation=False)
        assert TrainConfig(algo=algo).critic_perturbation is True
    cfg = TrainConfig(critic_perturbation=False)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert json.loads(cfg.to_json())["critic_perturbation"] is False


def test_old_config_json_without_the_field_loads_as_the_paper(tmp_path):
    data = TrainConfig().to_dict()
    del data["critic_perturbation"]
    (tmp_path / "config.json").write_text(json.dumps(data))
    assert TrainConfig.from_json(tmp_path / "config.json").critic_perturbation is True


def test_cli_flag_maps_to_the_field(tmp_path, capsys):
    parser = build_parser()
    assert config_from_args(parser.parse_args(["train"])).critic_perturbation is True
    assert config_from_args(parser.parse_args(["train", "--no-critic-perturbation"])).critic_perturbation is False
    rc = main(["train", "--algo", "maddpg", "--no-critic-perturbation", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "critic_perturbation=False is an RMAAC option" in err.strip().splitlines()[-1]
    rc = main(["train", "--no-critic-perturbation", "--no-reg", "--out", str(tmp_path / "y")])
    assert rc == 2 and "no gradient" in capsys.readouterr().err


@pytest.mark.parametrize("adversary_update", ["simultaneous", "sequential"])
def test_trainer_runs_and_the_state_adversaries_learn(tmp_path, adversary_update):
    """(d) a tiny run with critic_perturbation=False trains, its state adversaries' parameters change,
    its buffer holds no b, and its config says so."""
    cfg = TrainConfig(algo="rmaac", scenario="cn", episodes=6, warmup_frames=50, batch_size=32, iterations=2,
                      hidden=16, buffer_size=2000, checkpoint_every=0, frames_per_update=50,
                      critic_perturbation=False, adversary_update=adversary_update)
    trainer = Trainer(cfg, tmp_path / "run")
    before = [p.detach().clone() for p in trainer.parts.loss.adversary_parameters()]
    summary = trainer.run()
    assert summary["update_rounds"] >= 2
    after = trainer.parts.loss.adversary_parameters()
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    assert all(torch.isfinite(p).all() for p in after)
    sample = trainer.buffer.sample()
    assert not any("perturbation" in str(k) for k in sample.keys(True, True)), list(sample.keys(True, True))
    assert TrainConfig.from_json(tmp_path / "run" / "config.json").critic_perturbation is False


def test_cli_train_then_eval_a_qsa_run(tmp_path, capsys):
    """A q(s, a) run trained by `mgspa train --no-critic-perturbation` reloads from its config.json
    (its critics built without b) and evaluates, also under the critic attack."""
    out = tmp_path / "run"
    flags = ["--scenario", "cn", "--episodes", "4", "--warmup-frames", "50", "--batch-size", "32", "--iterations", "2",
             "--hidden", "16", "--buffer-size", "2000", "--frames-per-update", "50", "--no-progress"]
    assert main(["train", "--algo", "rmaac", "--no-critic-perturbation", *flags, "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    assert json.loads((out / "config.json").read_text())["critic_perturbation"] is False
    for attack in ("trained", "critic"):
        assert main(["eval", str(out), "--attack", attack, "--episodes", "2", "--json"]) == 0
        res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert res["attack"] == attack and res["episodes"] == 2
