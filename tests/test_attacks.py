"""Worst-case attacks (torchrl_mgspa.evaluation.attacks): bounds, and that they really hurt.

The "trained toy run" is a crafted policy on cooperative navigation (simple_spread): agent i moves
towards landmark i (its action is a monotone function of the landmark's relative position in its
observation), written into the weights of a real run's actors. It scores far better than a random
policy, so an attack that misleads it must show in the reward.
"""

from __future__ import annotations

import torch
import pytest
from tensordict import TensorDict

from torchrl_mgspa.evaluation import ATTACK_CHOICES, evaluate, load_run
from torchrl_mgspa.evaluation.reference import write_go_to_landmark_run
from torchrl_mgspa.evaluation.attacks import BestResponseOptions, GradientAttack, _plateaued, critic_value
from torchrl_mgspa.perturbations import PerturbationSet
from torchrl_mgspa.training import TrainConfig
from torchrl_mgspa.training.checkpoint import save_weights


@pytest.fixture(scope="module")
def crafted_run(tmp_path_factory):
    return write_go_to_landmark_run(tmp_path_factory.mktemp("crafted") / "run", epsilon=0.5)


def _mean(res):
    return res["teams"]["agent"]["mean_reward"]


@pytest.fixture(scope="module")
def clean_reward(crafted_run):
    return _mean(evaluate(crafted_run, attack="none", episodes=4, seed=3))


def test_crafted_policy_is_good(crafted_run, clean_reward):
    # Sanity of the fixture: the crafted policy beats zero-ish actions by a wide margin.
    run = load_run(crafted_run)
    with torch.no_grad():
        for p in run.parts.actors["agent"].parameters():
            p.zero_()
    idle_dir = crafted_run.parent / "idle"
    save_weights(run.parts.loss, idle_dir, config=run.config, episodes_trained=0)
    assert clean_reward > _mean(evaluate(idle_dir, attack="none", episodes=4, seed=3)) + 5


@pytest.mark.parametrize("attack", ["mad", "critic"])
def test_gradient_attacks_within_eps_in_the_env(crafted_run, attack, tmp_path):
    from torchrl_mgspa.loggers import read_mcap

    log = tmp_path / "e.mcap"
    res = evaluate(crafted_run, attack=attack, episodes=2, seed=3, log_path=log, attack_options={"steps": 3})
    assert res["gradient_attack"]["steps"] == 3
    # b and s̃ - s as the env produced them: recompute with the transform on fresh env data.
    run = load_run(crafted_run)
    from torchrl_mgspa.evaluation.attacks import build_attack_env

    env, _ = build_attack_env(run, run.config.replace(num_envs=1), attack, seed=1, options={"steps": 3})
    with torch.no_grad():
        roll = env.rollout(10, run.parts.actors["agent"])
    env.close()
    b = roll["agent", "perturbation"]
    diff = roll["agent", "observation"] - roll["agent", "true_observation"]
    assert torch.allclose(b, diff, atol=1e-6)
    assert b.abs().max() <= 0.5 + 1e-6
    assert b.abs().max() > 0.1  # it does perturb
    assert log.is_file() and read_mcap(log) is not None


def test_mad_lowers_reward(crafted_run, clean_reward):
    attacked = _mean(evaluate(crafted_run, attack="mad", episodes=4, seed=3))
    uniform = _mean(evaluate(crafted_run, attack="uniform", episodes=4, seed=3))
    assert attacked < clean_reward - 1.0
    # A directed attack hurts more than random noise of the same size.
    assert attacked < uniform


def test_best_response_lowers_reward_within_budget(crafted_run, clean_reward):
    opts = {"max_episodes": 8, "episodes_per_round": 4, "updates_per_round": 3, "batch_size": 32, "min_rounds": 10}
    res = evaluate(crafted_run, attack="best-response", episodes=4, seed=3, attack_options=opts)
    br = res["best_response"]
    assert br["episodes"] == 8 and br["rounds"] == 2 and br["stopped"] == "budget"
    assert _mean(res) < clean_reward - 1.0


def test_best_response_adversary_stays_in_eps(crafted_run):
    from torchrl_mgspa.evaluation.attacks import train_best_response

    run = load_run(crafted_run)
    cfg = run.config.replace(num_envs=1, epsilon=0.2, norm="l2")
    advs, info = train_best_response(run, cfg, options=BestResponseOptions(
        max_episodes=4, episodes_per_round=2, updates_per_round=2, batch_size=16), seed=0)
    s = torch.randn(64, 3, 18) * 5
    b = advs["agent"].perturbation(s)
    assert (b.norm(dim=-1) <= 0.2 + 1e-5).all()
    assert info["rounds"] == 2
    # The per-group returns, one per round, add up to the returns the plateau rule reads.
    assert set(info["group_returns"]) == set(run.parts.specs)
    sums = [sum(r) for r in zip(*info["group_returns"].values())]
    assert sums == pytest.approx(info["adversary_returns"], rel=1e-5, abs=1e-5)


def test_best_response_on_round_sees_each_round_and_a_budget_is_a_prefix(crafted_run):
    # A budget's training is the prefix of a larger budget's: the adversaries after round 2 of a 3-round run
    # equal those of a 2-round run (same computation replayed, so bitwise).
    from torchrl_mgspa.evaluation.attacks import train_best_response

    run = load_run(crafted_run)
    cfg = run.config.replace(num_envs=2)
    base = {"episodes_per_round": 2, "updates_per_round": 2, "batch_size": 16, "min_rounds": 100}
    seen = []

    def on_round(advs, episodes):
        seen.append((episodes, {k: v.clone() for k, v in advs["agent"].state_dict().items()}))

    _, info = train_best_response(run, cfg, options=BestResponseOptions(max_episodes=6, **base), seed=1,
                                  on_round=on_round)
    assert [e for e, _ in seen] == [2, 4, 6] and info["rounds"] == 3
    short, _ = train_best_response(load_run(crafted_run), cfg, options=BestResponseOptions(max_episodes=4, **base),
                                   seed=1)
    for k, v in short["agent"].state_dict().items():
        assert torch.equal(v, seen[1][1][k]), k
    assert any(not torch.equal(v, seen[2][1][k]) for k, v in short["agent"].state_dict().items())


def _toy_loss():
    from torchrl.data import Bounded

    from torchrl_mgspa.modules.actors import GroupSpec, make_actors
    from torchrl_mgspa.modules.critics import make_critics
    from torchrl_mgspa.objectives import MADDPGLoss

    specs = {"adversary": GroupSpec(1, 4, Bounded(0.0, 1.0, (1, 3))), "agent": GroupSpec(2, 5, Bounded(0.0, 1.0, (2, 3)))}
    actors = make_actors(specs, num_cells=[16])
    loss = MADDPGLoss(actors, make_critics(specs, num_cells=[16]))
    return specs, actors, loss


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_critic_attack_lowers_own_critic_value_and_respects_set(norm):
    specs, actors, loss = _toy_loss()
    mask = torch.tensor([True, True, False, True, True])
    psets = {"adversary": PerturbationSet(0.3, norm=norm),
             "agent": PerturbationSet(0.3, norm=norm, mask=mask, n_agents=2, obs_dim=5)}
    attack = GradientAttack(psets, actors, objective="critic", loss=loss, steps=10, seed=0)
    s = {"adversary": torch.randn(32, 1, 4), "agent": torch.randn(32, 2, 5)}

    def value(b):
        td = {g: s[g] + b[g] for g in s}
        a = {g: actors[g](TensorDict({(g, "observation"): td[g]}, [32]))[g, "action"] for g in s}
        return critic_value(loss, s, a).item()

    b = attack.attack(s)
    zero = {g: torch.zeros_like(v) for g, v in s.items()}
    assert value(b) < value(zero) - 1e-3
    for g in s:
        assert psets[g].contains(b[g]).all()
    assert (b["agent"][..., 2] == 0).all()  # the masked feature is never perturbed
    assert not any(p.grad is not None for p in loss.parameters())  # nothing accumulates in the run's nets


def test_mad_objective_beats_random_start():
    specs, actors, loss = _toy_loss()
    psets = {g: PerturbationSet(0.3) for g in specs}
    s = {"adversary": torch.randn(32, 1, 4), "agent": torch.randn(32, 2, 5)}
    pgd = GradientAttack(psets, actors, objective="mad", steps=10, seed=0)
    start_only = GradientAttack(psets, actors, objective="mad", steps=1, step_size=1e-9, seed=0)
    clean = pgd._actions(s)

    def dev(b):
        a = pgd._actions({g: s[g] + b[g] for g in s})
        return sum((a[g] - clean[g]).pow(2).sum() for g in s).item()

    assert dev(pgd.attack(s)) > 1.5 * dev(start_only.attack(s))


def test_plateau_rule():
    opts = BestResponseOptions(window=2, tol=0.02, min_rounds=4)
    assert not _plateaued([1.0, 1.0, 1.0], opts)  # too few rounds
    assert _plateaued([10.0, 10.0, 10.05, 10.05], opts)  # +0.5% < 2%
    assert not _plateaued([10.0, 10.0, 12.0, 12.0], opts)  # +20%
    assert _plateaued([10.0, 10.0, 8.0, 8.0], opts)  # got worse: stop


def test_bad_input_is_a_value_error(crafted_run):
    with pytest.raises(ValueError, match="attack_options"):
        evaluate(crafted_run, attack="none", episodes=1, attack_options={"steps": 2})
    with pytest.raises(ValueError, match="unknown options"):
        evaluate(crafted_run, attack="mad", episodes=1, attack_options={"bogus": 1})
    with pytest.raises(ValueError, match="max_episodes"):
        BestResponseOptions(max_episodes=0)
    with pytest.raises(ValueError, match="objective"):
        GradientAttack({"a": PerturbationSet(0.1)}, {"a": None}, objective="fgsm")
    assert {"best-response", "critic", "mad"} <= set(ATTACK_CHOICES)


def test_restated_choice_lists_match_their_source():
    """The torch-free modules (the CLI, the config, the report) restate a choice list; each equals the
    one the computation checks against, and importing them does not import torch."""
    import subprocess
    import sys

    from torchrl_mgspa.bench.core_report import WORST
    from torchrl_mgspa.evaluation import WORST_CASE_ATTACKS, attacks
    from torchrl_mgspa.loggers import records
    from torchrl_mgspa.perturbations import NORMS
    from torchrl_mgspa.training import config

    assert attacks.WORST_CASE_ATTACKS is WORST_CASE_ATTACKS
    assert ATTACK_CHOICES[-len(WORST_CASE_ATTACKS):] == WORST_CASE_ATTACKS
    assert tuple(WORST) == WORST_CASE_ATTACKS
    assert tuple(config.NORMS) == tuple(NORMS) and records.NORMS is NORMS
    code = ("import sys; import torchrl_mgspa.bench.core_report, torchrl_mgspa.training.config, "
            "torchrl_mgspa.cli.evaluate; print('torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.split() == ["False"], (r.stdout, r.stderr)


def test_cli_attack_choices_match_and_history_refused(crafted_run, tmp_path):
    from torchrl_mgspa.cli import evaluate as cli_eval
    from torchrl_mgspa.cli import main

    assert tuple(cli_eval.ATTACKS) == tuple(ATTACK_CHOICES)
    assert main([ "eval", str(crafted_run), "--attack", "none", "--attack-steps", "3", "--episodes", "1"]) == 2
    cfg = TrainConfig.from_json(crafted_run / "config.json").replace(history=4)
    run = load_run(crafted_run)
    from torchrl_mgspa.evaluation.attacks import build_attack_env

    with pytest.raises(ValueError, match="history"):
        build_attack_env(run, cfg, "critic", seed=0)


def test_play_episodes_gives_exactly_the_asked_episodes_in_order(crafted_run):
    # 5 episodes from 2 side-by-side envs: three rollout calls, the last one's second episode dropped;
    # the same seed replayed gives the same episodes, and evaluate() scores exactly these.
    from torchrl_mgspa.evaluation import play_episodes, team_returns
    from torchrl_mgspa.training.build import build_env, build_psets

    run = load_run(crafted_run)
    cfg = run.config.replace(num_envs=2)

    def play():
        torch.manual_seed(3)
        env = build_env(cfg, psets=build_psets(cfg, run.parts.specs), attack="none", seed=3)
        eps = list(play_episodes(env, run.parts.policy, 5, max_steps=cfg.max_steps))
        env.close()
        return eps

    eps = play()
    assert [e.batch_size for e in eps] == [torch.Size([cfg.max_steps])] * 5
    assert torch.equal(torch.stack(eps).get(("next", "agent", "reward")),
                       torch.stack(play()).get(("next", "agent", "reward")))
    mean = sum(float(team_returns(e, ["agent"])["agent"]) for e in eps) / 5
    assert evaluate(crafted_run, attack="none", episodes=5, seed=3, num_envs=2)["teams"]["agent"]["mean_reward"] == pytest.approx(mean, rel=1e-12)
