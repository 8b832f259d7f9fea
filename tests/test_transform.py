"""StatePerturbation on mpe2 envs: keys, bounds, reset, specs, attacks, seeds, collectors, bad input."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import PettingZooWrapper, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torchrl_mgspa.modules import StateAdversary, make_state_adversaries
from torchrl_mgspa.perturbations import PerturbationSet
from torchrl_mgspa.transforms import StatePerturbation

warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")


def _base(scenario: str = "simple_spread_v3", max_cycles: int = 25):
    import importlib

    module = importlib.import_module(f"mpe2.{scenario}")
    return PettingZooWrapper(
        module.parallel_env(continuous_actions=True, max_cycles=max_cycles),
        use_mask=False,
        categorical_actions=False,
    )


def _saturated(adv: StateAdversary) -> StateAdversary:
    with torch.no_grad():
        for p in adv.parameters():
            p.mul_(30.0)
    return adv


def _spread_env(**kw):
    base = _base()
    adv = StateAdversary(PerturbationSet(kw.pop("epsilon", 0.5), norm=kw.pop("norm", "linf")),
                         group="agent", n_agents=3, obs_dim=18, **kw.pop("adv_kw", {}))
    return TransformedEnv(base, StatePerturbation(adversaries={"agent": adv}, seed=0, **kw)), adv


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_reset_and_step_are_perturbed_within_epsilon(norm):
    env, adv = _spread_env(norm=norm, epsilon=0.3)
    _saturated(adv)
    td = env.reset()
    s, s_tilde, b = td["agent", "true_observation"], td["agent", "observation"], td["agent", "perturbation"]
    assert (s_tilde - s).abs().max() > 0.1  # the reset observation IS perturbed
    torch.testing.assert_close(s_tilde, s + b)
    assert adv.pset.contains(s_tilde - s).all()
    roll = env.rollout(5)
    for prefix in ((), ("next",)):
        s = roll[(*prefix, "agent", "true_observation")]
        s_tilde = roll[(*prefix, "agent", "observation")]
        torch.testing.assert_close(s_tilde, s + roll[(*prefix, "agent", "perturbation")])
        assert adv.pset.contains(s_tilde - s).all()
        assert (s_tilde - s).abs().max() > 0.1
    # step_mdp carried the perturbed next obs to the root of the following step.
    torch.testing.assert_close(roll["agent", "observation"][1:], roll["next", "agent", "observation"][:-1])


def test_true_observation_is_the_clean_env_observation():
    # Same seed, clean env vs. perturbed env: the true observation equals the clean one.
    clean = _base()
    clean.set_seed(3)
    env, _ = _spread_env()
    env.set_seed(3)
    torch.testing.assert_close(env.reset()["agent", "true_observation"], clean.reset()["agent", "observation"])


def test_check_env_specs_single_group():
    env, _ = _spread_env(format="gaussian", sigma=0.5)
    check_env_specs(env)
    spec = env.observation_spec["agent"]
    assert set(spec.keys()) >= {"observation", "true_observation", "perturbation"}


def test_check_env_specs_multi_group_and_mpe_adversary_group_is_attacked():
    base = _base("simple_adversary_v3")
    advs = make_state_adversaries(base, 0.4)
    env = TransformedEnv(base, StatePerturbation(adversaries=advs, seed=0))
    check_env_specs(env)
    for adv in advs.values():
        _saturated(adv)
    td = env.reset()
    for g, (n, d) in {"adversary": (1, 8), "agent": (2, 10)}.items():
        diff = td[g, "observation"] - td[g, "true_observation"]
        assert diff.shape == (n, d)
        assert 0.2 < diff.abs().max() <= 0.4 + 1e-6


@pytest.mark.parametrize("attack", ["none", "random", "fixed-gaussian", "uniform", "laplace"])
def test_fixed_attacks_pass_check_env_specs(attack):
    env = TransformedEnv(_base("simple_adversary_v3"),
                         StatePerturbation({"agent": PerturbationSet(0.3)}, attack=attack, seed=0))
    check_env_specs(env)
    td = env.rollout(3)
    diff = td["next", "agent", "observation"] - td["next", "agent", "true_observation"]
    torch.testing.assert_close(td["next", "agent", "perturbation"], diff)
    # Groups not configured are untouched.
    assert ("adversary", "true_observation") not in td.keys(True)
    if attack == "none":
        assert (diff == 0).all()
    elif attack == "uniform":
        assert 0 < diff.abs().max() <= 0.3
    else:
        assert diff.abs().max() > 0.3  # unbounded noise, as in the paper


def test_gradients_reach_adversary_through_f_in_both_formats():
    for fmt in ("linear", "gaussian"):
        adv = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=3, obs_dim=18)
        t = StatePerturbation(adversaries={"agent": adv}, format=fmt, sigma=0.2, seed=0)
        td = TensorDict({("agent", "true_observation"): torch.randn(16, 3, 18)}, [16])
        out = t(td)
        # A downstream function of s̃ only (as the agent's policy / critic would be).
        loss = (out["agent", "observation"] ** 2).sum()
        loss.backward()
        for name, p in adv.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, (fmt, name)


def test_laplace_with_adversary_stores_b_and_centres_on_it():
    adv = _saturated(StateAdversary(PerturbationSet(0.5), group="agent", n_agents=3, obs_dim=18))
    t = StatePerturbation(adversaries={"agent": adv}, attack="laplace", laplace_scale=0.01, seed=0)
    s = torch.randn(64, 3, 18)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        s_tilde, b = t.perturb("agent", s)
        b_adv = adv.perturbation(s)
    torch.testing.assert_close(b, b_adv)
    assert (s_tilde - s - b).abs().mean() < 0.02  # Laplace(b, 0.01): mean |noise| = 0.01


def test_same_seed_same_noise_and_set_seed():
    def run(seed):
        t = StatePerturbation({"agent": PerturbationSet(0.3)}, attack="random", seed=seed)
        env = TransformedEnv(_base(), t)
        env.set_seed(0)
        return env.rollout(4)["next", "agent", "perturbation"]

    torch.testing.assert_close(run(1), run(1))
    assert (run(1) - run(2)).abs().max() > 1e-3
    t = StatePerturbation({"agent": PerturbationSet(0.3)}, attack="uniform", seed=7)
    s = torch.zeros(5, 3, 18)
    a = t.perturb("agent", s)[0]
    assert t.set_seed(7) == 7
    torch.testing.assert_close(t.perturb("agent", s)[0], a)


def test_adversary_exploration_noise_follows_exploration_type_and_seed():
    adv = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=3, obs_dim=18, exploration_sigma=0.2)
    t = StatePerturbation(adversaries={"agent": adv}, seed=0)
    s = torch.randn(8, 3, 18)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        d1, d2 = t.perturb("agent", s)[1], t.perturb("agent", s)[1]
    torch.testing.assert_close(d1, d2)
    with set_exploration_type(ExplorationType.RANDOM):
        t.set_seed(11)
        r1 = t.perturb("agent", s)[1]
        t.set_seed(11)
        r2 = t.perturb("agent", s)[1]
    torch.testing.assert_close(r1, r2)
    assert (r1 - d1).abs().max() > 1e-3


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(attack="fgsm"), r"attack must be one of \('adversary', 'none'"),
        (dict(format="cubic"), r"format must be one of \('linear', 'gaussian'\)"),
        (dict(sigma=-1.0), "sigma"),
        (dict(sigma=float("inf")), "sigma"),
        (dict(laplace_scale=-1.0, attack="laplace"), "laplace_scale"),
        (dict(attack="adversary"), "needs adversaries"),
        (dict(attack="gaussian"), "needs adversaries"),
        (dict(attack="random", format="gaussian"), "format"),
        (dict(seed=1.5, attack="random"), "seed"),
    ],
)
def test_bad_transform_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StatePerturbation({"agent": PerturbationSet(0.3)}, **kwargs)


def test_bad_groups_and_sizes():
    adv = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=3, obs_dim=18)
    with pytest.raises(ValueError, match="does not use adversaries"):
        StatePerturbation(adversaries={"agent": adv}, attack="uniform")
    with pytest.raises(ValueError, match=r"adversaries\['other'\] was built for group 'agent'"):
        StatePerturbation(adversaries={"other": adv})
    with pytest.raises(ValueError, match="psets"):
        StatePerturbation(attack="random")
    with pytest.raises(ValueError, match=r"psets\['agent'\] is not adversaries\['agent'\].pset"):
        StatePerturbation({"agent": PerturbationSet(0.5)}, adversaries={"agent": adv})
    # Unknown group, discovered when the env's spec is built.
    env = TransformedEnv(_base(), StatePerturbation({"predator": PerturbationSet(0.3)}, attack="random"))
    with pytest.raises(ValueError, match=r"unknown group 'predator'.*\['agent'\]"):
        env.reset()
    # An adversary built for another size.
    wrong = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=3, obs_dim=10)
    env = TransformedEnv(_base(), StatePerturbation(adversaries={"agent": wrong}))
    with pytest.raises(ValueError, match=r"group 'agent'.*obs_dim=18.*obs_dim=10"):
        env.reset()
    # Per-agent ε of the wrong size for the env's group.
    env = TransformedEnv(_base(), StatePerturbation({"agent": PerturbationSet([0.1, 0.2], n_agents=2)},
                                                    attack="uniform"))
    with pytest.raises(ValueError, match=r"group 'agent'.*n_agents=3"):
        env.reset()
    # A mask of the wrong size.
    env = TransformedEnv(_base(), StatePerturbation({"agent": PerturbationSet(0.1, mask=[True] * 5, obs_dim=5)},
                                                    attack="uniform"))
    with pytest.raises(ValueError, match=r"group 'agent'.*obs_dim=18"):
        env.reset()
