"""The three losses on real rollouts of both backends (mpe2 and VMAS), through StatePerturbation."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_mgspa.envs import make_env
from torchrl_mgspa.modules.actors import group_specs, make_actors, make_collector_policy, make_exploration
from torchrl_mgspa.modules.adversary import make_state_adversaries
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import M3DDPGLoss, MADDPGLoss, RMAACLoss


@pytest.mark.parametrize("backend", ["mpe2", "vmas"])
def test_losses_on_rollouts_of_physical_deception(backend):
    # "pd" = simple_adversary: MPE's "adversary" group (1 agent, obs 8) and "agent" group (2, obs 10).
    pytest.importorskip(backend)
    from torchrl_mgspa.transforms import StatePerturbation

    base = make_env("pd", backend=backend, num_envs=2 if backend == "vmas" else 1, seed=0, max_steps=4)
    state_advs = make_state_adversaries(base, 0.2)
    env = TransformedEnv(base, StatePerturbation(adversaries=state_advs, seed=0))
    specs = group_specs(env)
    assert {g: (s.n_agents, s.obs_dim) for g, s in specs.items()} == {"adversary": (1, 8), "agent": (2, 10)}
    actors = make_actors(env)
    policy = make_collector_policy(actors, make_exploration(env, sigma_init=0.2))
    td = env.rollout(4, policy, break_when_any_done=False).reshape(-1)
    assert (td["next", "agent", "truncated"][-1]).all() and not td["next", "agent", "terminated"].any()

    losses = {
        "maddpg": MADDPGLoss(actors, make_critics(env)),
        "m3ddpg": M3DDPGLoss(actors, make_critics(env)),
        "rmaac": RMAACLoss(actors, make_critics(env, with_perturbation=True), state_advs),
    }
    for name, loss in losses.items():
        out = loss(td.detach())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        assert torch.isfinite(total), name
        total.backward()
        for p in loss.critic_parameters() + loss.actor_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
            p.grad = None
