"""MPE2VecEnv against the path it replaces: torchrl's SerialEnv of PettingZooWrappers.

Every comparison is entry by entry, on the same seed and the same scripted actions; the off-by-one
test shows these comparisons can fail. Both paths run mpe2's own physics, but the vectorised one
collates (and for in-box actions steps) them by other code, so float entries are compared to float32
rounding (``conftest.assert_close_f32``: relative 1e-5, absolute 1e-6 of the entry's magnitude; a
step or a copy out of place moves an observation by ~1e-2 or more), dtypes, shapes, integer and
boolean entries exactly. What must not be touched at all (the rows a partial reset or step leaves)
and the same run replayed (seeding, resume) stay bit for bit.
"""

from __future__ import annotations

import functools
import itertools

import pytest
import torch
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from conftest import assert_close_f32, assert_tensordicts_close
from torchrl_mgspa.envs import SCENARIOS, MPE2VecEnv, make_env
from torchrl_mgspa.envs.scenarios import mpe2_module_name
from torchrl_mgspa.training.trainer import _env_rngs

SPECS = ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec", "full_state_spec")


def pair(scenario: str, *, num_envs: int = 3, seed: int = 0, **kw):
    return (make_env(scenario, num_envs=num_envs, seed=seed, **kw),
            make_env(scenario, num_envs=num_envs, seed=seed, vectorized=False, **kw))


def scripted_actions(env, steps: int, *, seed: int = 0) -> dict[str, torch.Tensor]:
    """(steps, *batch, n, act_dim) per group: uniform on [-0.1, 1.1], so mpe2 also clips some."""
    gen = torch.Generator().manual_seed(seed)
    return {g: torch.rand((steps, *spec["action"].shape), generator=gen) * 1.2 - 0.1
            for g, spec in env.full_action_spec.items()}


def scripted_policy(actions: dict[str, torch.Tensor]):
    counter = itertools.count()

    def policy(td):
        t = next(counter)
        for g, a in actions.items():
            td.set((g, "action"), a[t].clone())
        return td

    return policy


def assert_same(a, b):
    assert_tensordicts_close(a, b)


def rollout(env, actions, steps):
    return env.rollout(steps, policy=scripted_policy(actions), break_when_any_done=False)


@pytest.mark.parametrize("scenario", ["cn", "pd", "pp"])
def test_specs_group_map_and_keys_equal_the_serial_env(scenario):
    new, old = pair(scenario)
    assert isinstance(new, MPE2VecEnv) and isinstance(old, SerialEnv)
    for name in SPECS:
        assert getattr(new, name) == getattr(old, name), name
    assert new.batch_size == old.batch_size == (3,)
    assert new.reset_keys == old.reset_keys and new.done_keys == old.done_keys
    assert new.group_map == make_env(scenario).group_map  # the bare PettingZooWrapper's


@pytest.mark.parametrize("scenario", ["cn", "pd"])  # pd: two groups of different sizes
def test_rollout_across_episode_boundaries_equals_the_serial_env(scenario):
    new, old = pair(scenario, seed=7)
    actions = scripted_actions(new, 60)
    a, b = rollout(new, actions, 60), rollout(old, actions, 60)
    assert_same(a, b)
    # two 25-step episodes ended inside the rollout and the copies were reset
    assert a["next", "truncated"].squeeze(-1).sum(-1).tolist() == [2, 2, 2]
    # after the end, the next step starts from the reset observation, not from the last one
    assert not torch.equal(a["agent", "observation"][:, 25], a["next", "agent", "observation"][:, 24])


def test_copy_i_is_seeded_seed_plus_i_and_an_off_by_one_seed_is_caught():
    new = make_env("pd", num_envs=3, seed=0)
    shifted = make_env("pd", num_envs=3, seed=1, vectorized=False)  # its copy i is our copy i + 1
    actions = scripted_actions(new, 30)
    a = rollout(new, actions, 30)
    b = rollout(shifted, {g: torch.roll(x, -1, dims=1) for g, x in actions.items()}, 30)
    assert_same(a[1:], b[:2])
    with pytest.raises(AssertionError):
        assert_same(a, b)


def test_partial_reset_resets_only_the_masked_copies_like_the_serial_env():
    new, old = pair("pd", num_envs=4, seed=3)
    actions = scripted_actions(new, 40)
    runs = []
    for env in (new, old):
        td = env.reset()
        out = []
        for t in range(40):
            if t == 10:
                before = td.clone()
                gens = [g.bit_generator.state for g in _env_rngs(env)]
                td.set("_reset", torch.tensor([[True], [False], [True], [False]]))
                td = env.reset(td)
                out.append(("reset", td.clone()))
                if env is new:
                    obs, prev = td["agent", "observation"], before["agent", "observation"]
                    assert torch.equal(obs[[1, 3]], prev[[1, 3]])
                    assert not torch.equal(obs[0], prev[0]) and not torch.equal(obs[2], prev[2])
                    after = [g.bit_generator.state for g in _env_rngs(env)]
                    assert [a == b for a, b in zip(after, gens)] == [False, True, False, True]
            for g, a in actions.items():
                td.set((g, "action"), a[t].clone())
            step, td = env.step_and_maybe_reset(td)
            out.append((t, step.clone()))
        runs.append(out)
    for (tag_a, x), (tag_b, y) in zip(*runs):
        assert tag_a == tag_b
        assert_same(x, y)
    # the copies reset at step 10 end their episode 10 steps after the others (each auto-reset
    # by step_and_maybe_reset, itself a partial reset)
    ends = {t: s["next", "truncated"].squeeze(-1).nonzero().flatten().tolist()
            for t, s in runs[0] if t != "reset" and s["next", "truncated"].any()}
    assert ends == {24: [1, 3], 34: [0, 2]}


def test_partial_step_steps_only_the_masked_copies_like_the_serial_env():
    new, old = pair("cn", num_envs=3, seed=2)
    actions = scripted_actions(new, 2)
    outs = []
    for env in (new, old):
        td = env.reset().set(("agent", "action"), actions["agent"][0].clone())
        td = env.step_mdp(env.step(td)).set(("agent", "action"), actions["agent"][1].clone())
        before = td.clone()
        td.set("_step", torch.tensor([True, False, True]))
        outs.append(env.step(td)["next"])
    assert_same(*outs)
    nxt = outs[0]
    # the copy not stepped keeps its observation and gets no reward
    assert torch.equal(nxt["agent", "observation"][1], before["agent", "observation"][1])
    assert not torch.equal(nxt["agent", "observation"][0], before["agent", "observation"][0])
    assert torch.equal(nxt["agent", "reward"][1], torch.zeros(3, 1))


def test_set_seed_chains_like_the_serial_env():
    new, old = pair("cn", num_envs=3, seed=0)
    assert new.set_seed(11) == old.set_seed(11)
    actions = scripted_actions(new, 30, seed=1)
    a, b = rollout(new, actions, 30), rollout(old, actions, 30)
    assert_same(a, b)
    c = make_env("cn", num_envs=3, seed=0)
    assert not torch.equal(rollout(c, actions, 30)["agent", "observation"], a["agent", "observation"])


@pytest.mark.parametrize("scenario", ["cn", "pp"])
def test_check_env_specs(scenario):
    check_env_specs(make_env(scenario, num_envs=2, seed=0))


def test_vectorized_keyword_picks_the_env_and_rejects_non_bools():
    assert isinstance(make_env("cn", num_envs=2), MPE2VecEnv)
    assert isinstance(make_env("cn", num_envs=2, vectorized=False), SerialEnv)
    single = make_env("cn", vectorized=True)
    assert isinstance(single, PettingZooWrapper) and single.batch_size == ()
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="vectorized must be True or False"):
            make_env("cn", num_envs=2, vectorized=bad)
    with pytest.raises(ValueError, match="num_envs"):
        MPE2VecEnv(SCENARIOS["cn"].mpe2_module_path, num_envs=0)


@pytest.mark.parametrize("scenario", ["cn", "pd"])
def test_a_batch_of_one_copy_rolls_out_as_the_bare_wrapper(scenario):
    """``batched=True`` (what the trainer asks for) gives MPE2VecEnv with batch (1,): the bare
    PettingZooWrapper's rollout with a leading dim of one, across episode boundaries."""
    one, bare = make_env(scenario, seed=3, batched=True), make_env(scenario, seed=3)
    assert isinstance(one, MPE2VecEnv) and one.batch_size == (1,)
    assert isinstance(bare, PettingZooWrapper) and bare.batch_size == ()
    for name in SPECS:
        assert getattr(one, name) == getattr(bare, name).expand(1, *getattr(bare, name).shape)
    actions = scripted_actions(one, 60)
    assert_same(rollout(one, actions, 60)[0], rollout(bare, {g: a[:, 0] for g, a in actions.items()}, 60))
    assert isinstance(make_env(scenario, batched=True, vectorized=False), SerialEnv)
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="batched must be True or False"):
            make_env(scenario, batched=bad)


def test_a_one_env_training_run_equals_the_bare_wrapper_run(tmp_path, monkeypatch):
    """num_envs=1 runs on a batch of one copy: same episode rewards and parameters as the run on the
    bare PettingZooWrapper (to float32 rounding), state adversaries and update rounds included."""
    from torchrl_mgspa.loggers import read_mcap
    from torchrl_mgspa.training import TrainConfig, Trainer
    from torchrl_mgspa.training import build as build_mod
    from torchrl_mgspa.training.checkpoint import load_checkpoint

    cfg = TrainConfig(algo="rmaac", scenario="pd", episodes=8, warmup_frames=50, batch_size=32,
                      iterations=2, hidden=16, buffer_size=1000, frames_per_update=50, seed=2)
    one = Trainer(cfg, tmp_path / "one")
    assert isinstance(one.parts.env.base_env, MPE2VecEnv)
    one.run()
    monkeypatch.setattr(build_mod, "make_env", lambda *a, **kw: make_env(*a, **{**kw, "batched": False}))
    bare = Trainer(cfg, tmp_path / "bare")
    assert isinstance(bare.parts.env.base_env, PettingZooWrapper)
    bare.run()
    rewards = [[sorted(e["reward"].items()) for e in read_mcap(d).episodes] for d in (tmp_path / "one", tmp_path / "bare")]
    assert len(rewards[0]) == 8 and [[k for k, _ in e] for e in rewards[0]] == [[k for k, _ in e] for e in rewards[1]]
    assert [v for e in rewards[0] for _, v in e] == pytest.approx([v for e in rewards[1] for _, v in e], rel=1e-5, abs=1e-6)
    p1, p2 = (load_checkpoint(d / "checkpoint.pt")["loss"] for d in (tmp_path / "one", tmp_path / "bare"))
    assert p1.keys() == p2.keys() and p1
    for k in p1:
        assert_close_f32(p1[k], p2[k])


def test_scenario_keywords_reach_every_copy_and_bad_ones_are_refused():
    env = make_env("cn", num_envs=2, seed=0, N=4)
    assert env.full_observation_spec["agent", "observation"].shape[:2] == (2, 4)
    with pytest.raises(ValueError, match="unknown scenario keyword"):
        make_env("cn", num_envs=2, bogus=1)


def test_trainer_sees_every_copys_generator_and_restoring_them_replays_the_resets():
    env = TransformedEnv(make_env("cn", num_envs=3, seed=0))
    gens = _env_rngs(env)
    assert len(gens) == 3 and gens == env.base_env.np_random_generators()
    states = [g.bit_generator.state for g in gens]
    first = env.reset()["agent", "observation"]
    for g, s in zip(_env_rngs(env), states):
        g.bit_generator.state = s
    assert torch.equal(env.reset()["agent", "observation"], first)
    assert not torch.equal(env.reset()["agent", "observation"], first)


@pytest.mark.parametrize("history", [1, 4])
def test_training_env_stack_equals_the_serial_env_path(monkeypatch, history):
    """State adversaries (StatePerturbation), the history transform and the exploring policy on
    top: the same rollout on either base env."""
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training import build as build_mod

    cfg = TrainConfig(algo="rmaac", scenario="pd", num_envs=2, history=history, episodes=4, hidden=16,
                      batch_size=32, buffer_size=1000, seed=5)
    new = build_mod.build_components(cfg)
    monkeypatch.setattr(build_mod, "make_env", functools.partial(make_env, vectorized=False))
    old = build_mod.build_components(cfg)
    assert isinstance(new.env.base_env, MPE2VecEnv) and isinstance(old.env.base_env, SerialEnv)
    rolls = []
    for parts in (new, old):
        torch.manual_seed(0)
        rolls.append(parts.env.rollout(30, parts.policy, break_when_any_done=False))
    assert_same(*rolls)
    keys = set(rolls[0].keys(True, True))
    assert ("agent", "perturbation") in keys
    assert (("agent", "observation_history") in keys) == (history > 1)


class _Crash(RuntimeError):
    pass


def test_training_on_the_vectorised_env_resumes_bit_for_bit(tmp_path, monkeypatch):
    from torchrl_mgspa.loggers import read_mcap
    from torchrl_mgspa.training import TrainConfig, Trainer
    from torchrl_mgspa.training.checkpoint import load_checkpoint

    cfg = TrainConfig(algo="maddpg", scenario="cn", num_envs=2, episodes=8, warmup_frames=50, batch_size=32,
                      iterations=2, hidden=16, buffer_size=1000, checkpoint_every=4, frames_per_update=50)
    ref, run = tmp_path / "ref", tmp_path / "run"
    trainer = Trainer(cfg, ref)
    assert isinstance(trainer.parts.env.base_env, MPE2VecEnv)
    trainer.run()
    # the interrupted run dies in its 4th batch (episodes 7-8), after the checkpoint at episode 4
    on_batch, seen = Trainer._on_batch, itertools.count()

    def crashing(self, batch):
        if next(seen) == 3:
            raise _Crash
        on_batch(self, batch)

    monkeypatch.setattr(Trainer, "_on_batch", crashing)
    with pytest.raises(_Crash):
        Trainer(cfg, run).run()
    monkeypatch.setattr(Trainer, "_on_batch", on_batch)
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == 4
    Trainer(cfg, run, resume=True).run()
    rewards = [[e["reward"] for e in read_mcap(d).episodes] for d in (ref, run)]
    assert rewards[0] == rewards[1] and len(rewards[0]) == 8
    pr, pk = (load_checkpoint(d / "checkpoint.pt")["loss"] for d in (ref, run))
    assert all(torch.equal(pr[k], pk[k]) for k in pr)


# ----------------------------------------------------------------------------- the direct step
# MPE2VecEnv steps each copy's raw mpe2 env itself (not through PettingZoo's parallel/order/clip
# wrappers) when every action of the copy is inside its Box. The tests above script actions on
# [-0.1, 1.1], so they mostly exercise the fallback through the wrappers; these use actions inside
# the box (what the training policy sends) and check the direct step really ran.

# the installed mpe2's versions (mpe2 1.2 renamed simple_formation_v1 and simple_line_v1 to _v2)
OTHER_MPE2_MODULES = [mpe2_module_name(m) for m in ("collect_treasure", "simple", "simple_crypto", "simple_formation",
                                                    "simple_line", "simple_world_comm")]


def inbox_actions(env, steps: int, *, seed: int = 0) -> dict[str, torch.Tensor]:
    """(steps, *batch, n, act_dim) per group, uniform on [0, 1): inside mpe2's Box(0, 1)."""
    gen = torch.Generator().manual_seed(seed)
    return {g: torch.rand((steps, *spec["action"].shape), generator=gen)
            for g, spec in env.full_action_spec.items()}


def count_direct_steps(monkeypatch) -> list[int]:
    calls = []
    direct = MPE2VecEnv._direct_step

    def counting(self, i, *args):
        calls.append(i)
        return direct(self, i, *args)

    monkeypatch.setattr(MPE2VecEnv, "_direct_step", counting)
    return calls


def chain_state(env: MPE2VecEnv, i: int) -> dict:
    """Everything the wrapper chain's step changes in copy i's raw env and in the wrappers."""
    par = env._envs[i]
    raw = par.unwrapped
    return {
        "agents": list(raw.agents), "par_agents": list(par.agents), "selection": raw.agent_selection,
        "selector": (raw._agent_selector._current_agent, raw._agent_selector.selected_agent),
        "skip": getattr(raw, "_skip_agent_selection", None), "steps": raw.steps,
        "rewards": dict(raw.rewards), "cumulative": dict(raw._cumulative_rewards),
        "terminations": dict(raw.terminations), "truncations": dict(raw.truncations),
        "actions": [None if a is None else a.tolist() for a in raw.current_actions],
        "world": [(e.state.p_pos.tolist(), e.state.p_vel.tolist()) for e in raw.world.entities],
        "updated": par.aec_env._has_updated,
    }


@pytest.mark.parametrize("scenario", list(SCENARIOS) + OTHER_MPE2_MODULES)
def test_direct_step_equals_the_serial_env_for_every_mpe2_scenario(scenario, monkeypatch):
    calls = count_direct_steps(monkeypatch)
    new, old = pair(scenario, num_envs=2, seed=3)
    actions = inbox_actions(new, 30)
    a, b = rollout(new, actions, 30), rollout(old, actions, 30)
    assert_same(a, b)
    assert len(calls) == 2 * 30  # every copy, every step, crossing the episode end at 25
    assert a["next", "truncated"].squeeze(-1).sum(-1).tolist() == [1, 1]


@pytest.mark.parametrize("scenario", ["pd", "cc"])  # pd: two groups; cc: communication actions
def test_direct_step_leaves_the_wrapper_chain_in_the_state_the_chain_leaves(scenario, monkeypatch):
    calls = count_direct_steps(monkeypatch)
    direct, chain = (make_env(scenario, num_envs=2, seed=1) for _ in range(2))
    chain._direct = False
    for env in (direct, chain):
        # copy 1 terminates after 7 steps: the termination branch and the dead-agent cleanup
        raw = env._envs[1].unwrapped
        raw.scenario.is_terminal = functools.partial(lambda raw, world: raw.steps == 7, raw)
    actions = inbox_actions(direct, 30, seed=4)
    tds = [env.reset() for env in (direct, chain)]
    terminated, truncated = [], []
    for t in range(30):
        steps = []
        for n, env in enumerate((direct, chain)):
            for g, act in actions.items():
                tds[n].set((g, "action"), act[t].clone())
            step, tds[n] = env.step_and_maybe_reset(tds[n])
            steps.append(step)
        assert_same(*steps)
        for i in range(2):
            assert chain_state(direct, i) == chain_state(chain, i), (t, i)
        terminated.append(steps[0]["next", "terminated"].flatten().tolist())
        truncated.append(steps[0]["next", "truncated"].flatten().tolist())
    # copy 1 terminated every 7 steps (and was reset), copy 0 ran to the 25-step truncation
    assert [t for t, f in enumerate(terminated) if f[1]] == [6, 13, 20, 27]
    assert [t for t, f in enumerate(terminated) if f[0]] == []
    assert [t for t, f in enumerate(truncated) if any(f)] == [24]
    assert len(calls) == 2 * 30


def test_success_on_the_last_cycle_ends_the_episode_as_the_installed_mpe2_does(monkeypatch):
    # mpe2 1.1 lets the time limit win (truncated), mpe2 1.2 the success (terminated): the direct step
    # must follow the installed release, so it is compared with the chain on that very cycle.
    from torchrl_mgspa.envs.mpe2_vec import _SUCCESS_FIRST_BY_RELEASE, _mpe2_release

    calls = count_direct_steps(monkeypatch)
    direct, chain = (make_env("cn", num_envs=2, seed=2, max_steps=5) for _ in range(2))
    chain._direct = False
    for env in (direct, chain):
        for i in range(2):
            raw = env._envs[i].unwrapped
            raw.scenario.is_terminal = functools.partial(lambda raw, world: raw.steps == 5, raw)
    actions = inbox_actions(direct, 5, seed=1)
    tds = [env.reset() for env in (direct, chain)]
    for t in range(5):
        steps = []
        for n, env in enumerate((direct, chain)):
            for g, act in actions.items():
                tds[n].set((g, "action"), act[t].clone())
            steps.append(env.step(tds[n])["next"])
            tds[n] = steps[-1].clone()
        assert_same(*steps)
        for i in range(2):
            assert chain_state(direct, i) == chain_state(chain, i), (t, i)
    assert len(calls) == 2 * 5
    success_first = _SUCCESS_FIRST_BY_RELEASE[_mpe2_release()]
    assert steps[0]["terminated"].flatten().tolist() == [success_first] * 2
    assert steps[0]["truncated"].flatten().tolist() == [not success_first] * 2


def test_direct_step_state_at_an_episode_end_before_the_reset():
    direct, chain = (make_env("cn", num_envs=2, seed=0) for _ in range(2))
    chain._direct = False
    actions = inbox_actions(direct, 25)
    outs = []
    for env in (direct, chain):
        td = env.reset()
        for t in range(25):
            td.set(("agent", "action"), actions["agent"][t].clone())
            td = env.step(td)
            out = td["next"]
            td = env.step_mdp(td)
        outs.append(out)
    assert_same(*outs)
    assert outs[0]["truncated"].all()
    for i in range(2):
        state = chain_state(direct, i)
        assert state == chain_state(chain, i)
        assert state["agents"] == [] and state["par_agents"] == []  # the chain removed the dead agents
    # and a step without reset is refused on both paths
    for env in (direct, chain):
        td.set(("agent", "action"), actions["agent"][0].clone())
        with pytest.raises(ValueError, match="no live agents"):
            env.step(td)


def test_out_of_box_actions_go_through_the_clip_wrapper_per_copy(monkeypatch):
    calls = count_direct_steps(monkeypatch)
    new, old = pair("cn", num_envs=3, seed=5)
    actions = inbox_actions(new, 30)
    act = actions["agent"]
    act[3, 1, 0, 2] = 1.25   # copy 1 above the box at step 3
    act[4, 2, 2, 0] = -0.5   # copy 2 below it at step 4
    act[5, 0, 1, 4] = 1.0 + 1e-6  # a hair above (float32): still outside
    a, b = rollout(new, actions, 30), rollout(old, actions, 30)
    assert_same(a, b)
    assert len(calls) == 3 * 30 - 3
    # the clipped action moved copy 1 as the in-box action 1.0 would have
    clipped = act.clone()
    clipped[3, 1, 0, 2] = 1.0
    clipped[4, 2, 2, 0] = 0.0
    clipped[5, 0, 1, 4] = 1.0
    c = rollout(make_env("cn", num_envs=3, seed=5), {"agent": clipped}, 30)
    # (through the clip wrapper there, the direct step here: two paths)
    assert_close_f32(c["next", "agent", "observation"], a["next", "agent", "observation"])


def test_a_nan_action_is_refused_as_the_clip_wrapper_refuses_it():
    for env in pair("cn", num_envs=2, seed=0):
        td = env.reset()
        action = torch.rand(2, 3, 5)
        action[1, 2, 3] = float("nan")
        with pytest.raises(AssertionError, match="nan action"):
            env.step(td.set(("agent", "action"), action))


def test_other_wrapper_chains_are_stepped_through_the_wrappers():
    import importlib

    from mpe2._mpe_utils.simple_env import SimpleEnv

    cn = importlib.import_module(SCENARIOS["cn"].mpe2_module_path)

    from torchrl_mgspa.envs.mpe2_vec import _direct_steppable

    assert _direct_steppable(cn.parallel_env(continuous_actions=True))
    assert not _direct_steppable(cn.parallel_env(continuous_actions=True, render_mode="rgb_array"))
    assert not _direct_steppable(cn.parallel_env(continuous_actions=False))  # AssertOutOfBounds, Discrete

    class Stepping(type(cn.raw_env())):
        def step(self, action):
            return SimpleEnv.step(self, action)

    par = cn.parallel_env(continuous_actions=True)
    par.aec_env.env.env.__class__ = Stepping
    assert not _direct_steppable(par)
    env = MPE2VecEnv(cn, num_envs=2, seed=0, render_mode="rgb_array")
    assert not env._direct
    ref = make_env("cn", num_envs=2, seed=0)
    actions = inbox_actions(env, 5)
    assert_same(rollout(env, actions, 5), rollout(ref, actions, 5))
