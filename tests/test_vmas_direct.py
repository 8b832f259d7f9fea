"""DirectVmasWrapper is torchrl's VmasWrapper entry by entry: steps, partial and full resets, infos, groups."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasWrapper
from torchrl.envs.transforms import Compose, StepCounter

pytest.importorskip("vmas")
import vmas  # noqa: E402

from torchrl_mgspa.envs import DirectVmasWrapper, GroupDone, make_env  # noqa: E402


def _make(cls, scenario: str, num_envs: int, **kwargs):
    # VMAS draws every env's resets from ONE module-level random state, which make_env(seed=...)
    # reseeds: the two wrappers are therefore built and driven one after the other, not side by side.
    venv = vmas.make_env(scenario, num_envs=num_envs, continuous_actions=True, seed=3, max_steps=None, **kwargs)
    return cls(venv, categorical_actions=False)


def _assert_same(a, b, where):
    assert set(a.keys(True, True)) == set(b.keys(True, True)), where
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, (where, key)
        assert torch.equal(x, y), (where, key)


def _drive(env, steps: int, seed: int) -> list:
    """Every output of a fixed sequence of random actions, steps and partial resets."""
    torch.manual_seed(seed)  # VMAS keeps its own random state apart from torch's global one
    outputs = [env.reset()]
    td = outputs[-1].clone()
    for t in range(steps):
        td.update(env.full_action_spec.rand())
        out = env.step(td)
        outputs.append(out.clone())
        td = out.get("next").clone()
        if t % 4 == 3:  # partial reset of every other env, as a collector does after a done
            mask = torch.zeros(*env.batch_size, 1, dtype=torch.bool)
            mask[::2] = True
            td.set("_reset", mask)
            td = env.reset(td)
            outputs.append(td.clone())
    return outputs


@pytest.mark.parametrize("scenario,kwargs", [
    ("simple_spread", {}),              # CN: one group
    ("simple_speaker_listener", {}),    # two groups of different sizes of observation and action
    ("simple_adversary", {}),           # MPE adversary (predator) group before the agent group
    ("navigation", {"n_agents": 2}),    # a scenario with infos
])
def test_direct_wrapper_matches_vmas_wrapper(scenario, kwargs):
    ref = _make(VmasWrapper, scenario, 4, **kwargs)
    ref_out = _drive(ref, 9, seed=0)
    new = _make(DirectVmasWrapper, scenario, 4, **kwargs)
    assert new._direct_plan() is not None
    assert new.full_observation_spec == ref.full_observation_spec
    assert new.full_action_spec == ref.full_action_spec and new.full_done_spec == ref.full_done_spec
    new_out = _drive(new, 9, seed=0)
    assert len(ref_out) == len(new_out)
    for k, (a, b) in enumerate(zip(ref_out, new_out)):
        _assert_same(a, b, f"output {k}")


def test_direct_wrapper_under_make_env_chain_matches():
    """make_env's chain (StepCounter truncation at max_steps, GroupDone) over each wrapper."""
    rollouts = []
    for cls in (VmasWrapper, DirectVmasWrapper):
        venv = vmas.make_env("simple_spread", num_envs=3, continuous_actions=True, seed=1, max_steps=None)
        base = cls(venv, categorical_actions=False, group_map={"agent": [a.name for a in venv.agents]})
        env = TransformedEnv(base, Compose(StepCounter(max_steps=4), GroupDone({"agent": 3})))
        torch.manual_seed(0)
        rollouts.append(env.rollout(10, break_when_any_done=False))
    _assert_same(rollouts[0], rollouts[1], "rollout")
    assert bool(rollouts[1]["next", "agent", "truncated"][:, 3].all())  # the horizon was crossed and reset


def test_make_env_uses_the_direct_wrapper():
    env = make_env("cn", backend="vmas", num_envs=2, seed=0)
    assert type(env.base_env) is DirectVmasWrapper and env.base_env._direct_plan() is not None


def test_discrete_actions_take_vmas_wrapper_step():
    venv = vmas.make_env("simple_spread", num_envs=2, continuous_actions=False, seed=0)
    env = DirectVmasWrapper(venv, categorical_actions=True)
    assert env._direct_plan() is None
    td = env.rollout(2)
    assert td["next", "agents", "observation"].shape[:2] == (2, 2)
