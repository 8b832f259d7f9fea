"""make_collector_policy's direct policy against the TensorDictSequential of the same modules.

Every comparison is entry by entry from the same torch seed, so the exploration noise must come from
the same draws in the same order. The two policies run the networks through other calls (kernels,
summation orders), so float entries are compared to float32 rounding (``conftest.assert_close_f32``:
relative 1e-5, absolute 1e-6 of the entry's magnitude; a noise draw out of order or a wrong sigma
moves an action by ~0.1), integer and boolean entries exactly.
"""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from conftest import assert_close_f32, assert_tensordicts_close
from torchrl_mgspa.envs import make_env
from torchrl_mgspa.modules.actors import _DirectCollectorPolicy, make_actors, make_collector_policy, make_exploration


pytestmark = pytest.mark.numerics  # run again under ATEN_CPU_CAPABILITY=default by .ci/run


def assert_same(a, b):
    assert_tensordicts_close(a, b)


def policies(env, *, share_params=False, sigma_end=None, steps=1):
    actors = make_actors(env, share_params=share_params, num_cells=(16, 16))
    exploration = make_exploration(env, sigma_init=0.3, sigma_end=sigma_end, annealing_num_steps=steps)
    direct = make_collector_policy(actors, exploration)
    # the sequential policy build_components used to build: actor then exploration, group by group
    sequential = TensorDictSequential(*[m for g in actors for m in (actors[g], exploration[g])])
    return direct, sequential, exploration


@pytest.mark.parametrize("scenario,share_params", [("cn", False), ("pd", False), ("pd", True)])
@pytest.mark.parametrize("mode", [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC, None])
def test_direct_policy_equals_the_sequential_policy(scenario, share_params, mode):
    env = make_env(scenario, num_envs=3, seed=0)
    direct, sequential, _ = policies(env, share_params=share_params)
    assert isinstance(direct, _DirectCollectorPolicy)
    td = env.reset()
    outs = []
    for policy in (direct, sequential):
        torch.manual_seed(1)
        if mode is None:
            outs.append(policy(td.clone()))
        else:
            with set_exploration_type(mode):
                outs.append(policy(td.clone()))
    assert_same(*outs)
    for g in env.group_map:
        # exploration noise (sigma 0.3) moves actions far beyond rounding
        noisy = not torch.allclose(outs[0][g, "action"], outs[0][g, "action_param"].tanh().add(1).div(2),
                                   rtol=1e-5, atol=1e-6)
        assert noisy == (mode is not ExplorationType.DETERMINISTIC)


def test_direct_policy_follows_the_annealed_sigma_and_rolls_out_like_the_sequential_policy():
    env = make_env("pd", num_envs=2, seed=0)
    direct, sequential, exploration = policies(env, sigma_end=0.05, steps=10)
    for m in exploration.values():
        m.step(4)
    rolls = []
    for policy in (direct, sequential):
        torch.manual_seed(2)
        env.set_seed(3)
        with set_exploration_type(ExplorationType.RANDOM):
            rolls.append(env.rollout(30, policy, break_when_any_done=False))
    assert_same(*rolls)
    # the annealed sigma is in use: the same draws at the initial sigma give other actions
    first = rolls[0][:, 0].exclude("next")
    for m in exploration.values():
        m.sigma.fill_(0.3)
    torch.manual_seed(2)
    with set_exploration_type(ExplorationType.RANDOM):
        other = direct(first.clone())
    assert (other["agent", "action"] - first["agent", "action"]).abs().max() > 1e-3


def test_direct_policy_gradients_equal_the_sequential_policy():
    env = make_env("cn", num_envs=2, seed=0)
    direct, sequential, _ = policies(env)
    td = env.reset()
    grads = []
    for policy in (direct, sequential):
        policy.zero_grad()
        torch.manual_seed(0)
        with set_exploration_type(ExplorationType.RANDOM):
            policy(td.clone())["agent", "action"].square().sum().backward()
        grads.append([p.grad.clone() for p in policy.parameters()])
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads):
        assert_close_f32(a, b)


def test_other_module_layouts_get_the_sequential_policy():
    env = make_env("cn", num_envs=2, seed=0)
    actors = make_actors(env, num_cells=(8,))
    assert isinstance(make_collector_policy(actors), _DirectCollectorPolicy)
    spec = make_exploration(env)["agent"].spec
    safe = {"agent": AdditiveGaussianModule(spec=spec, sigma_init=0.1, sigma_end=0.1, action_key=("agent", "action"),
                                            safe=True)}
    assert type(make_collector_policy(actors, safe)) is TensorDictSequential
    hooked = make_actors(env, num_cells=(8,))
    hooked["agent"][1].register_forward_hook(lambda *a: None)
    assert type(make_collector_policy(hooked)) is TensorDictSequential
    plain = {"agent": TensorDictModule(torch.nn.Linear(18, 5), in_keys=[("agent", "observation")],
                                       out_keys=[("agent", "action")])}
    assert type(make_collector_policy(plain)) is TensorDictSequential
    with pytest.raises(ValueError, match="no actor"):
        make_collector_policy(actors, {"adversary": safe["agent"]})
