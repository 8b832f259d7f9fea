"""StateAdversary (the paper's state adversary ĩ, not MPE's "adversary" group): bounds, gradients, modes."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mgspa.modules import StateAdversary, make_state_adversaries
from torchrl_mgspa.perturbations import PerturbationSet

N, D = 3, 6


def _td(batch=8, n=N, d=D, group="agent", scale=5.0):
    return TensorDict({(group, "true_observation"): torch.randn(batch, n, d) * scale}, [batch])


def _big_weights(adv: StateAdversary) -> None:
    # Large weights saturate the squash: the output sits at the boundary of B(ε).
    with torch.no_grad():
        for p in adv.parameters():
            p.mul_(50.0)


@pytest.mark.parametrize("norm", ["linf", "l2"])
@pytest.mark.parametrize("stochastic", [False, True])
def test_output_in_set_even_when_saturated(norm, stochastic):
    eps = torch.tensor([0.1, 0.5, 2.0])
    adv = StateAdversary(PerturbationSet(eps, norm=norm, n_agents=N), group="agent", n_agents=N, obs_dim=D,
                         stochastic=stochastic, exploration_sigma=3.0)
    _big_weights(adv)
    with set_exploration_type(ExplorationType.RANDOM):  # noise and sampling on: still inside
        b = adv(_td())["agent", "perturbation"]
    size = b.abs().amax(-1) if norm == "linf" else b.norm(dim=-1)
    assert (size <= eps + 1e-5).all()
    # Saturated: some agent reaches (nearly) its own radius, so the bound is tight, not vacuous.
    assert (size.amax(0) > 0.9 * eps).all()


def test_deterministic_mode_is_deterministic_and_random_mode_explores():
    adv = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D, exploration_sigma=0.2)
    td = _td()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        b1 = adv(td.clone())["agent", "perturbation"]
        b2 = adv(td.clone())["agent", "perturbation"]
    torch.testing.assert_close(b1, b2)
    with set_exploration_type(ExplorationType.RANDOM):
        b3 = adv(td.clone())["agent", "perturbation"]
    assert (b3 - b1).abs().max() > 1e-3
    # The noise is N(0, 0.2²) before the projection: the spread matches that scale.
    assert 0.1 < (b3 - b1).std() < 0.3


def test_outside_any_context_the_default_exploration_type_decides():
    td = _td()
    adv = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D, exploration_sigma=0.2)
    assert not adv.explores()
    b1, b2 = adv(td.clone())["agent", "perturbation"], adv(td.clone())["agent", "perturbation"]
    torch.testing.assert_close(b1, b2)  # a loss on replay data gets the noise-free b
    with set_exploration_type(ExplorationType.RANDOM):
        assert adv.explores()
    noisy = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D, exploration_sigma=0.2,
                           default_exploration_type=ExplorationType.RANDOM)
    assert (noisy(td.clone())["agent", "perturbation"] - noisy(td.clone())["agent", "perturbation"]).abs().max() > 0
    with set_exploration_type(ExplorationType.MEAN):
        assert not noisy.explores()


def test_no_exploration_when_sigma_zero():
    adv = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D)
    td = _td()
    with set_exploration_type(ExplorationType.RANDOM):
        b1 = adv(td.clone())["agent", "perturbation"]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        b2 = adv(td.clone())["agent", "perturbation"]
    torch.testing.assert_close(b1, b2)


def test_stochastic_uses_mean_in_deterministic_mode_and_reparameterises():
    pset = PerturbationSet(1.0)
    adv = StateAdversary(pset, group="agent", n_agents=N, obs_dim=D, stochastic=True)
    td = _td()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = adv(td.clone())
    torch.testing.assert_close(out["agent", "perturbation"], pset.squash(out["agent", "perturbation_loc"]))
    with set_exploration_type(ExplorationType.RANDOM):
        out = adv(td.clone())
    b = out["agent", "perturbation"]
    assert (b - pset.squash(out["agent", "perturbation_loc"])).abs().max() > 1e-3
    # rsample: the gradient reaches the scale head too (a plain .sample() would cut it).
    b.sum().backward()
    last_bias = [p for p in adv.net.parameters()][-1]
    assert last_bias.shape[-1] == 2 * D
    assert last_bias.grad[..., D:].abs().sum() > 0  # the scale half
    assert isinstance(adv.get_dist(td), torch.distributions.Normal)


def test_same_generator_seed_same_noise():
    adv = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D, stochastic=True,
                         exploration_sigma=0.3)
    td = _td()
    with set_exploration_type(ExplorationType.RANDOM):
        b1 = adv(td.clone(), generator=torch.Generator().manual_seed(5))["agent", "perturbation"]
        b2 = adv(td.clone(), generator=torch.Generator().manual_seed(5))["agent", "perturbation"]
        b3 = adv(td.clone(), generator=torch.Generator().manual_seed(6))["agent", "perturbation"]
    torch.testing.assert_close(b1, b2)
    assert (b1 - b3).abs().max() > 1e-4


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_gradients_reach_every_parameter_when_saturated(norm):
    # The public code clips: a saturated adversary then gets zero gradient. squash must not.
    adv = StateAdversary(PerturbationSet(0.5, norm=norm), group="agent", n_agents=N, obs_dim=D)
    with torch.no_grad():
        for p in adv.parameters():
            p.mul_(3.0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        b = adv(_td(scale=20.0))["agent", "perturbation"]
    assert (adv.pset.size(b) > 0.45).any()
    (b * torch.randn_like(b)).sum().backward()
    for name, p in adv.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_per_agent_parameters_vs_shared():
    per_agent = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D)
    shared = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D, share_params=True)
    n_per = sum(p.numel() for p in per_agent.parameters())
    n_sh = sum(p.numel() for p in shared.parameters())
    assert n_per == N * n_sh
    # Paper's default: 2 hidden layers of 64, ReLU.
    linears = [m for m in shared.net.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [64, 64, D]
    assert any(isinstance(m, torch.nn.ReLU) for m in shared.net.modules())
    # Same input for every agent: shared params give identical b, per-agent params do not.
    s = torch.randn(4, 1, D).expand(4, N, D)
    td = TensorDict({("agent", "true_observation"): s}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        bs = shared(td.clone())["agent", "perturbation"]
        bp = per_agent(td.clone())["agent", "perturbation"]
    torch.testing.assert_close(bs[:, 0], bs[:, 1])
    assert (bp[:, 0] - bp[:, 1]).abs().max() > 1e-5


def test_own_vs_centralised_input():
    torch.manual_seed(1)
    own = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D)
    cen = StateAdversary(PerturbationSet(1.0), group="agent", n_agents=N, obs_dim=D, centralised=True)
    s = torch.randn(4, N, D)
    s2 = s.clone()
    s2[:, 1] += 1.0  # change only agent 1's true observation
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        b_own = own.perturbation(s), own.perturbation(s2)
        b_cen = cen.perturbation(s), cen.perturbation(s2)
    # Own observation: agent 0's b is unaffected. Global state: it changes.
    torch.testing.assert_close(b_own[0][:, 0], b_own[1][:, 0])
    assert (b_cen[0][:, 0] - b_cen[1][:, 0]).abs().max() > 1e-5


def test_mask_respected():
    mask = torch.tensor([True, False, True, False, False, True])
    adv = StateAdversary(PerturbationSet(0.5, mask=mask, obs_dim=D), group="agent", n_agents=N, obs_dim=D,
                         exploration_sigma=1.0)
    with set_exploration_type(ExplorationType.RANDOM):  # the exploration noise must respect the mask too
        b = adv(_td())["agent", "perturbation"]
    assert (b[..., ~mask] == 0).all()
    assert (b[..., mask] != 0).any()


def test_observation_size_mismatch_names_group_and_sizes():
    adv = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=N, obs_dim=D)
    with pytest.raises(ValueError, match=r"group 'agent'.*obs_dim=6.*\(8, 3, 7\)"):
        adv(_td(d=7))
    with pytest.raises(ValueError, match=r"group 'agent'.*n_agents=3"):
        adv(_td(n=2))
    with pytest.raises(ValueError, match=r"group 'agent'.*true_observation"):
        adv(TensorDict({("agent", "observation"): torch.zeros(2, N, D)}, [2]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(n_agents=0), "n_agents"),
        (dict(obs_dim=-1), "obs_dim"),
        (dict(exploration_sigma=-0.1), "exploration_sigma"),
        (dict(exploration_sigma=float("nan")), "exploration_sigma"),
        (dict(num_cells=[]), "num_cells"),
        (dict(num_cells=[64, 0]), "num_cells"),
        (dict(group=""), "group"),
        (dict(default_exploration_type=ExplorationType.MODE), "default_exploration_type"),
        (dict(pset=0.5), "pset"),
        (dict(pset=PerturbationSet([0.1, 0.2], n_agents=2)), "n_agents"),
        (dict(pset=PerturbationSet(0.1, obs_dim=5)), "obs_dim"),
    ],
)
def test_bad_arguments(kwargs, match):
    base = dict(pset=PerturbationSet(0.5), group="agent", n_agents=N, obs_dim=D)
    base.update(kwargs)
    pset = base.pop("pset")
    with pytest.raises(ValueError, match=match):
        StateAdversary(pset, **base)


def test_get_dist_needs_stochastic():
    adv = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=N, obs_dim=D)
    with pytest.raises(ValueError, match="stochastic"):
        adv.get_dist(_td())


def test_make_state_adversaries_from_spec():
    spec = Composite(
        adversary=Composite(observation=Unbounded(shape=(1, 8)), shape=(1,)),
        agent=Composite(observation=Unbounded(shape=(2, 10)), shape=(2,)),
    )
    advs = make_state_adversaries(spec, 0.5, share_params=True)
    assert set(advs) == {"adversary", "agent"}  # MPE's "adversary" GROUP gets a state adversary too
    assert (advs["adversary"].n_agents, advs["adversary"].obs_dim) == (1, 8)
    assert (advs["agent"].n_agents, advs["agent"].obs_dim) == (2, 10)
    assert advs["agent"].in_keys == [("agent", "true_observation")]
    only = make_state_adversaries(spec, {"agent": PerturbationSet(0.2)})
    assert set(only) == {"agent"}
    with pytest.raises(ValueError, match=r"pset_per_group.*'predator'.*\['adversary', 'agent'\]"):
        make_state_adversaries(spec, {"predator": PerturbationSet(0.2)})
