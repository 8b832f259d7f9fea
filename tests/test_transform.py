"""StatePerturbation on mpe2 envs: keys, bounds, reset, specs, attacks, seeds, collectors, bad input."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torchrl_mgspa.envs import make_env
from torchrl_mgspa.modules import StateAdversary, make_state_adversaries
from torchrl_mgspa.perturbations import PerturbationSet
from torchrl_mgspa.transforms import StatePerturbation

warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")


_SCENARIOS = {"simple_spread": "cn", "simple_adversary": "pd"}


def _base(scenario: str = "simple_spread", max_cycles: int = 25, **kw):
    # The package's factory: PettingZooWrapper over mpe2 with group-shaped done flags.
    return make_env(_SCENARIOS[scenario], max_steps=max_cycles, **kw)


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
    base = _base("simple_adversary")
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
    env = TransformedEnv(_base("simple_adversary"),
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


# ---------------------------------------------------------------- collectors and replay buffers
def _obs_policy(group="agent", act_dim=5):
    from tensordict.nn import TensorDictModule

    # A policy of the PERTURBED observation only: a = sigmoid(s̃[:act_dim]).
    return TensorDictModule(lambda o: o[..., :act_dim].sigmoid(), in_keys=[(group, "observation")],
                            out_keys=[(group, "action")])


def test_collector_fills_replay_buffer_with_clean_and_perturbed_observations():
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    env, adv = _spread_env(epsilon=0.4)
    _saturated(adv)
    collector = Collector(env, _obs_policy(), frames_per_batch=30, total_frames=60)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
    for data in collector:
        rb.extend(data.reshape(-1))
    collector.shutdown()
    assert len(rb) == 60
    sample = rb.sample(40)
    for prefix in ((), ("next",)):
        s = sample[(*prefix, "agent", "true_observation")]
        s_tilde = sample[(*prefix, "agent", "observation")]
        b = sample[(*prefix, "agent", "perturbation")]
        torch.testing.assert_close(s_tilde, s + b)
        assert adv.pset.contains(b).all() and b.abs().max() > 0.2
    # The stored b is the adversary's b of the stored true observation (exploration_sigma = 0 here), so a
    # loss can recompute it. Tolerance: batched vs. per-step float32 matmuls of a saturated net.
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        recomputed = adv.perturbation(sample["agent", "true_observation"])
    torch.testing.assert_close(sample["agent", "perturbation"], recomputed, atol=1e-3, rtol=1e-3)
    # The agents acted on s̃, not on s.
    torch.testing.assert_close(sample["agent", "action"], sample["agent", "observation"][..., :5].sigmoid())
    assert (sample["agent", "action"] - sample["agent", "true_observation"][..., :5].sigmoid()).abs().max() > 1e-3


def test_collector_explores_but_plain_calls_do_not():
    from torchrl.collectors import Collector

    env, adv = _spread_env(adv_kw=dict(exploration_sigma=0.3))
    collector = Collector(env, _obs_policy(), frames_per_batch=10, total_frames=10)
    data = next(iter(collector))
    collector.shutdown()
    b = data["next", "agent", "perturbation"]
    assert adv.pset.contains(b).all()
    noise = b - adv.perturbation(data["next", "agent", "true_observation"])  # no context: noise-free
    assert 0.1 < noise.std() < 0.4  # N(0, 0.3²) then projected into the box of 0.5


def _make_spread_env(adversaries, seed):
    return TransformedEnv(make_env("cn", max_steps=25), StatePerturbation(adversaries={"agent": adversaries}, seed=seed))


@pytest.mark.slow  # two spawned workers importing torch: ~10-30 s on 2 busy cores
@pytest.mark.timeout(180)
def test_adversary_weight_changes_reach_a_multiprocess_collector():
    from torchrl.collectors import MultiSyncCollector

    from torchrl_mgspa.transforms import SharedAdversaryEnvFactory

    adv = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=3, obs_dim=18)
    factory = SharedAdversaryEnvFactory(_make_spread_env, adv, seed=0)
    collector = MultiSyncCollector([factory, factory], _obs_policy(), frames_per_batch=16, total_frames=-1)
    try:
        it = iter(collector)
        first = next(it)["next", "agent", "perturbation"]
        assert first.std() > 1e-3  # a random net: b varies with s
        # In the main process only: last layer -> weight 0, bias 1, so b = ε·tanh(1) everywhere.
        with torch.no_grad():
            adv.net.params["4", "weight"].zero_()
            adv.net.params["4", "bias"].fill_(1.0)
        second = next(it)["next", "agent", "perturbation"]
    finally:
        collector.shutdown()
    # MultiSyncCollector sends "continue" to its workers only when the next batch is asked for, so every
    # frame of the second batch was produced after the change.
    torch.testing.assert_close(second, torch.full_like(second, 0.5 * float(torch.tanh(torch.tensor(1.0)))))


# ---------------------------------------------------------------- batched envs and history
def test_vmas_batched_env_is_perturbed_per_env_and_passes_specs():
    pytest.importorskip("vmas")
    base = make_env("cn", backend="vmas", num_envs=4, max_steps=5)
    advs = make_state_adversaries(base, 0.2)
    for a in advs.values():
        _saturated(a)
    env = TransformedEnv(base, StatePerturbation(adversaries=advs, seed=0))
    check_env_specs(env)
    td = env.reset()
    for g, a in advs.items():
        diff = td[g, "observation"] - td[g, "true_observation"]
        assert diff.shape[0] == 4
        assert a.pset.contains(diff).all() and diff.abs().max() > 0.1


def test_history_transform_stacks_perturbed_frames_and_resets():
    from torchrl_mgspa.transforms import history_transform

    base = _base("simple_adversary", max_cycles=6)
    advs = make_state_adversaries(base, 0.4, exploration_sigma=0.1)
    env = TransformedEnv(base, StatePerturbation(adversaries=advs, seed=0))
    env.append_transform(history_transform(["adversary", "agent"], 4))
    check_env_specs(env)
    assert env.observation_spec["agent", "observation_history"].shape == (2, 40)
    roll = env.rollout(10, break_when_any_done=False)  # episode of 6 steps, then a reset at t = 6
    for g, d in (("adversary", 8), ("agent", 10)):
        hist, obs = roll[g, "observation_history"], roll[g, "observation"]
        assert hist.shape[-1] == 4 * d
        # Newest frame last, and the frames are the PERTURBED observations.
        torch.testing.assert_close(hist[..., -d:], obs)
        torch.testing.assert_close(hist[5][..., 0:d], obs[2])
        torch.testing.assert_close(hist[5][..., 2 * d:3 * d], obs[4])
        assert (hist[..., -d:] - roll[g, "true_observation"]).abs().max() > 0
        # Reset: the history restarts, padded with the first observation of the new episode.
        for k in range(4):
            torch.testing.assert_close(hist[6][..., k * d:(k + 1) * d], obs[6])
        # Right after the first reset as well (t = 0).
        torch.testing.assert_close(hist[0][..., :d], obs[0])
        # The next-state history matches the following root's.
        torch.testing.assert_close(roll["next", g, "observation_history"][:5], hist[1:6])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(groups=[], h=4), "groups"),
        (dict(groups=["agent", "agent"], h=4), "duplicates"),
        (dict(groups=["agent"], h=0), r"h \(history length\)"),
        (dict(groups=["agent"], h=2.0), r"h \(history length\)"),
        (dict(groups=["agent"], h=4, padding="zeros"), "padding"),
        (dict(groups=["agent"], h=4, out_key="observation"), "out_key"),
    ],
)
def test_history_transform_bad_input(kwargs, match):
    from torchrl_mgspa.transforms import history_transform

    with pytest.raises(ValueError, match=match):
        history_transform(**kwargs)
