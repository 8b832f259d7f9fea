"""openai/maddpg's actor regulariser: exact value, only the actors get its gradient, and it can be off."""

import pytest
import torch
from torchrl.data import Bounded

from torchrl_mgspa.modules.actors import GroupSpec, make_actors
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import M3DDPGLoss, MADDPGLoss, RMAACLoss
from torchrl_mgspa.objectives.synthetic import random_batch
from torchrl_mgspa.perturbations import PerturbationSet

SPECS = {"adversary": GroupSpec(1, 8, Bounded(0.0, 1.0, (1, 5))), "agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))}


def _losses(actor_reg):
    torch.manual_seed(0)
    actors = make_actors(SPECS)
    advs = {g: StateAdversary(PerturbationSet(0.5), group=g, n_agents=s.n_agents, obs_dim=s.obs_dim) for g, s in SPECS.items()}
    return {
        "maddpg": MADDPGLoss(actors, make_critics(SPECS), actor_reg=actor_reg),
        "m3ddpg": M3DDPGLoss(actors, make_critics(SPECS), actor_reg=actor_reg),
        "rmaac": RMAACLoss(actors, make_critics(SPECS, with_perturbation=True), advs, actor_reg=actor_reg),
    }


def _expected_penalty(loss, batch, reg):
    # independent recomputation: run each actor on the observation it sees and square its pre-tanh output
    total = 0.0
    for g, actor in loss.actor_network.items():
        td = batch.select(*actor.in_keys).clone()
        if isinstance(loss, RMAACLoss):
            with torch.no_grad():
                b = loss.adversary_network[g](batch.select((g, "true_observation")).clone())[g, "perturbation"]
            td[g, "observation"] = batch[g, "true_observation"] + b
        actor(td)
        total = total + td[g, "action_param"].pow(2).mean(-1).mean(0).sum()
    return reg * total


@pytest.mark.parametrize("algo", ["maddpg", "m3ddpg", "rmaac"])
def test_penalty_is_exactly_openai_maddpgs(algo):
    batch = random_batch(SPECS, 32)
    with_reg, without = _losses(1e-3)[algo], _losses(0.0)[algo]
    la, _ = with_reg.loss_actor(batch)
    lb, _ = without.loss_actor(batch)
    assert torch.allclose(la - lb, _expected_penalty(with_reg, batch, 1e-3), rtol=1e-4, atol=1e-7)
    assert (la - lb).item() > 0


def test_joint_rmaac_step_gives_the_penalty_to_actors_only():
    batch = random_batch(SPECS, 32)
    reg, plain = _losses(1.0)["rmaac"], _losses(0.0)["rmaac"]
    grads = {}
    for name, loss in (("reg", reg), ("plain", plain)):
        la, _ = loss.loss_actor_and_adversary(batch)
        la.backward()
        grads[name] = {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None}
    adv = [n for n in grads["reg"] if n.startswith("adversary_network_params")]
    act = [n for n in grads["reg"] if n.startswith("actor_network_params")]
    assert adv and act
    assert all(torch.allclose(grads["reg"][n], grads["plain"][n]) for n in adv)
    assert any(not torch.allclose(grads["reg"][n], grads["plain"][n]) for n in act)


def test_bad_actor_reg_is_refused():
    with pytest.raises(ValueError, match="actor_reg must be a finite number >= 0"):
        MADDPGLoss(make_actors(SPECS), make_critics(SPECS), actor_reg=-1.0)
