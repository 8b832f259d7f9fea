"""DirectVmasWrapper is torchrl's VmasWrapper entry by entry: steps, partial and full resets, infos, groups.

Both wrap the same VMAS env, but they collate its outputs by other code, so float entries are compared
to float32 rounding (``conftest.assert_close_f32``: relative 1e-5, absolute 1e-6 of the entry's
magnitude; a step, an agent or an env out of place moves them by far more), dtypes, shapes, integer
and boolean entries exactly. Random states are states, not results: compared exactly.
"""

from __future__ import annotations

import os

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasWrapper
from torchrl.envs.transforms import Compose, StepCounter

pytest.importorskip("vmas")
import vmas  # noqa: E402

from conftest import assert_close_f32  # noqa: E402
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
        assert_close_f32(x, y, msg=(where, key))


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


# ----------------------------------------------------------------------------- lean random-state swap
def _rng_states():
    import random

    import numpy as np
    from vmas.simulator.environment.environment import Environment

    v = Environment.vmas_random_state
    return torch.random.get_rng_state(), np.random.get_state(), random.getstate(), v[0].clone(), v[1], v[2]


def _assert_same_states(a, b):
    import numpy as np

    assert torch.equal(a[0], b[0]), "global torch state"
    assert torch.equal(a[3], b[3]), "VMAS's torch state"
    for x, y, what in ((a[1], b[1], "global numpy"), (a[4], b[4], "VMAS's numpy")):
        assert x[0] == y[0] and np.array_equal(x[1], y[1]) and x[2:] == y[2:], what
    assert a[2] == b[2] and a[5] == b[5], "Python random"


def _drive_with(env, step_fn, steps: int):
    import random

    import numpy as np

    if step_fn is not None:
        env.base_env.__dict__["_direct_env_step"] = step_fn(env.base_env)
    torch.manual_seed(5)
    np.random.seed(5)
    random.seed(5)
    return _drive(env, steps, seed=5), _rng_states()


_VMAS_TABLE = ["cc", "nc", "cn", "pd", "ka", "ka+", "pp"]


@pytest.mark.parametrize("name", _VMAS_TABLE)
def test_lean_rng_step_equals_vmas_step(name):
    """Every VMAS scenario of the table steps with the torch-only swap, and gives the outputs AND the
    random states (global and VMAS's, torch, numpy, Python) of VMAS's own local_seed-wrapped step."""
    env = make_env(name, backend="vmas", num_envs=3, seed=0)
    env.base_env._direct_plan()
    lean = env.base_env.__dict__["_direct_env_step"]
    assert getattr(lean, "__self__", None) is not env.base_env._env, "the lean step is not used"
    ref_out, ref_states = _drive_with(env, lambda base: base._env.step, 9)
    new_env = make_env(name, backend="vmas", num_envs=3, seed=0)  # reseeds VMAS's process-wide state
    new_out, new_states = _drive_with(new_env, None, 9)
    assert len(ref_out) == len(new_out)
    for k, (a, b) in enumerate(zip(ref_out, new_out)):
        _assert_same(a, b, f"{name} output {k}")
    _assert_same_states(ref_states, new_states)


def _noisy_spread():
    from vmas.scenarios.mpe.simple_spread import Scenario

    class NoisySpread(Scenario):  # draws torch random numbers in every step (action noise)
        def make_world(self, batch_dim, device, **kwargs):
            world = super().make_world(batch_dim, device, **kwargs)
            for agent in world.agents:
                agent.action._u_noise = 0.3
                agent.action._u_noise_tensor = None
            return world

    return NoisySpread()


def test_lean_rng_step_draws_from_vmas_torch_state(monkeypatch):
    """A step that draws torch random numbers draws them from VMAS's state, as under local_seed."""
    import torchrl_mgspa.envs.vmas_direct as vd

    sources = vd._torch_only_rng_sources()
    monkeypatch.setattr(vd, "_torch_only_rng_sources", lambda: (*sources, os.path.abspath(__file__)))
    outs, states = [], []
    for lean in (False, True):
        venv = vmas.make_env(_noisy_spread(), num_envs=3, continuous_actions=True, seed=2, max_steps=None)
        env = TransformedEnv(DirectVmasWrapper(venv, categorical_actions=False), StepCounter(max_steps=50))
        env.base_env._direct_plan()
        assert (getattr(env.base_env.__dict__["_direct_env_step"], "__self__", None) is not venv) is True
        out, st = _drive_with(env, None if lean else (lambda base: base._env.step), 6)
        outs.append(out)
        states.append(st)
        td = env.reset()
        td.update(env.full_action_spec.rand())
        before = _rng_states()[3]
        env.step(td)
        assert not torch.equal(before, _rng_states()[3]), "the noisy scenario's step drew nothing"
    for k, (a, b) in enumerate(zip(*outs)):
        _assert_same(a, b, f"noisy output {k}")
    _assert_same_states(*states)


def test_other_scenarios_keep_vmas_step():
    venv = vmas.make_env("navigation", num_envs=2, continuous_actions=True, seed=0, n_agents=2)
    env = DirectVmasWrapper(venv, categorical_actions=False)
    assert env._direct_plan() is not None
    assert getattr(env.__dict__["_direct_env_step"], "__self__", None) is venv
