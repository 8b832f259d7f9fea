"""torchrl_mgspa.envs: every scenario builds on both backends with the same layout, and bad input is refused."""

from __future__ import annotations

import json
import sys

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_mgspa.cli import main as cli_main
from torchrl_mgspa.envs import (
    SCENARIOS,
    group_map_from_names,
    groups_of,
    list_scenarios,
    make_env,
    resolve_scenario,
    scenario_info,
)
from torchrl_mgspa.envs.scenarios import _installed_mpe2_modules, mpe2_module_name

NAMED = list_scenarios()
MODULES = ["simple_crypto_v3", "simple_world_comm_v3"]  # bare mpe2 module names, VMAS ports exist
BACKENDS = ["mpe2", "vmas"]


def _groups(env) -> list[str]:
    return [g for g in env.full_action_spec.keys() if (g, "action") in env.full_action_spec.keys(True, True)]


def test_table_has_the_papers_names_and_the_larger_variants():
    assert set(NAMED) == {"cc", "cn", "pd", "ka", "pp", "nc", "pp+", "cn+", "pd+", "ka+"}
    assert SCENARIOS["cn"].mpe2_module == "simple_spread"
    assert SCENARIOS["cc"].mpe2_module == "simple_reference"
    assert SCENARIOS["nc"].mpe2_module == "simple_speaker_listener"


def test_table_modules_resolve_to_the_installed_mpe2_release():
    # mpe2 1.1 has simple_spread_v3 / simple_tag_v3, mpe2 1.2 simple_spread_v4 / simple_tag_v4.
    installed = _installed_mpe2_modules()
    for spec in SCENARIOS.values():
        name = spec.based_on_name or spec.mpe2_module_name
        assert name in installed and name.rsplit("_v", 1)[0] == (spec.based_on or spec.mpe2_module)
    newest = max((m for m in installed if m.startswith("simple_spread_v")), key=lambda m: int(m.rsplit("_v", 1)[1]))
    assert SCENARIOS["cn"].mpe2_module_name == newest == mpe2_module_name("simple_spread")
    assert mpe2_module_name("simple_spread_v1") == "simple_spread_v1"  # explicit versions are taken as written
    with pytest.raises(ValueError, match="no module simple_nothing_v<N>"):
        mpe2_module_name("simple_nothing")


def test_a_versioned_name_the_installed_mpe2_lacks_names_the_one_it_has():
    installed = mpe2_module_name("simple_spread")
    other = "simple_spread_v3" if installed != "simple_spread_v3" else "simple_spread_v4"
    with pytest.raises(ValueError, match=rf"unknown scenario '{other}' \(the installed mpe2 has {installed} instead\)"):
        resolve_scenario(other)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("scenario", NAMED + MODULES)
def test_check_env_specs(scenario, backend):
    env = make_env(scenario, backend=backend, num_envs=2, seed=0, max_steps=4)
    check_env_specs(env)
    td = env.rollout(3)
    for g in _groups(env):
        n = env.full_action_spec[g, "action"].shape[-2]
        assert td["next", g, "reward"].shape == (2, 3, n, 1)
        for key in ("done", "terminated", "truncated"):
            assert td["next", g, key].shape == (2, 3, n, 1)
            assert (g, key) in env.done_keys
    env.close()


@pytest.mark.parametrize("scenario", NAMED + MODULES)
def test_group_layout_matches_between_backends(scenario):
    envs = {b: make_env(scenario, backend=b, num_envs=2, seed=0) for b in BACKENDS}
    tds = {b: e.rollout(2) for b, e in envs.items()}
    assert _groups(envs["mpe2"]) == _groups(envs["vmas"])
    for g in _groups(envs["mpe2"]):
        keys = {b: set(td[g].keys()) for b, td in tds.items()}
        next_keys = {b: set(td["next", g].keys()) for b, td in tds.items()}
        assert keys["mpe2"] == keys["vmas"], g
        assert next_keys["mpe2"] == next_keys["vmas"], g
        # same agents per group; feature sizes may differ (documented in docs/environments.md)
        assert tds["mpe2"][g].batch_size == tds["vmas"][g].batch_size
    info = {b: scenario_info(scenario, b) for b in BACKENDS}
    assert {g: i.n_agents for g, i in info["mpe2"].items()} == {g: i.n_agents for g, i in info["vmas"].items()}


@pytest.mark.parametrize("backend", BACKENDS)
def test_horizon_is_truncation_and_group_done_follows_root(backend):
    env = make_env("pd", backend=backend, num_envs=2, seed=1, max_steps=4)
    td = env.rollout(10, break_when_any_done=False)
    nxt = td["next"]
    expected = torch.tensor([t % 4 == 3 for t in range(10)])
    assert torch.equal(nxt["truncated"][0, :, 0], expected)
    assert not nxt["terminated"].any()  # VMAS alone would call the horizon a termination
    for g in ("adversary", "agent"):
        for key in ("done", "truncated", "terminated"):
            root = nxt[key].unsqueeze(-2).expand_as(nxt[g, key])
            assert torch.equal(nxt[g, key], root)
    # the env resets after the horizon: the first observation of episode 2 is not the last of episode 1
    assert not torch.allclose(td["next", "agent", "observation"][:, 3], td["agent", "observation"][:, 4])


@pytest.mark.parametrize("backend", BACKENDS)
def test_collector_runs_with_group_done_keys(backend):
    env = make_env("cn", backend=backend, num_envs=2, seed=0, max_steps=3)
    collector = Collector(env, policy=None, frames_per_batch=12, total_frames=12)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["next", "agent", "done"].shape[-2:] == (3, 1)
    assert batch["next", "agent", "done"].any()  # episodes of 3 steps ended and were reset
    assert batch["collector", "traj_ids"].unique().numel() > 2


@pytest.mark.parametrize("backend", BACKENDS)
def test_seeding(backend):
    def first_obs(seed):
        env = make_env("pp", backend=backend, num_envs=2, seed=seed)
        obs = env.reset()["adversary", "observation"].clone()
        env.close()
        return obs

    a, b, c = first_obs(3), first_obs(3), first_obs(4)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    assert not torch.allclose(a[0], a[1])  # the copies of a batch are different episodes


def test_mpe2_batch_is_vectorised_or_serial_and_single_env_is_unbatched():
    from torchrl_mgspa.envs import MPE2VecEnv

    env = make_env("cn", num_envs=3, seed=0)
    assert isinstance(env, MPE2VecEnv) and env.batch_size == (3,)
    serial = make_env("cn", num_envs=3, seed=0, vectorized=False)
    assert isinstance(serial, SerialEnv) and serial.batch_size == (3,)
    assert make_env("cn").batch_size == ()
    assert make_env("cn", backend="vmas", num_envs=1).batch_size == (1,)


def test_scenario_kwargs_change_the_team_sizes():
    assert scenario_info("cn", N=4)["agent"].n_agents == 4
    assert scenario_info("cn", "vmas", n_agents=4)["agent"].n_agents == 4
    info = scenario_info("ka+", num_good=3, num_adversaries=1)
    assert (info["adversary"].n_agents, info["agent"].n_agents) == (1, 3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_scenario_info_matches_the_env_and_bounds_are_uniform_in_a_group(backend):
    for scenario in NAMED:
        env = make_env(scenario, backend=backend, num_envs=1)
        info = scenario_info(scenario, backend)
        assert info == groups_of(env)
        td = env.rand_step(env.reset())
        for g, gi in info.items():
            assert td[g, "observation"].shape[-2:] == (gi.n_agents, gi.obs_dim)
            act = env.full_action_spec[g, "action"]
            low = act.space.low.reshape(-1, gi.n_agents, gi.action_dim)
            assert torch.equal(low, low[:, :1].expand_as(low))
            assert torch.equal(low[0, 0], torch.tensor(gi.action_low))
            assert all(lo < hi for lo, hi in zip(gi.action_low, gi.action_high))
        env.close()


def test_group_map_from_names():
    assert group_map_from_names(["adversary_0", "agent_0", "agent_1"]) == {
        "adversary": ["adversary_0"], "agent": ["agent_0", "agent_1"]}
    assert group_map_from_names(["lead_adversary_0", "solo"]) == {
        "lead_adversary": ["lead_adversary_0"], "solo": ["solo"]}


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(scenario="bogus"), "scenario"),
        (dict(scenario=3), "scenario"),
        (dict(scenario="cn", backend="gym"), "backend"),
        (dict(scenario="cn", num_envs=0), "num_envs"),
        (dict(scenario="cn", num_envs=2.0), "num_envs"),
        (dict(scenario="cn", num_envs=True), "num_envs"),
        (dict(scenario="cn", max_steps=0), "max_steps"),
        (dict(scenario="cn", backend="vmas", max_steps=-1), "max_steps"),
        (dict(scenario="cn", seed="1"), "seed"),
        (dict(scenario="cn", foo=1), "foo"),
        (dict(scenario="cn", max_cycles=10), "max_cycles"),
        (dict(scenario="cn", local_ratio=2.0), "local_ratio"),
        (dict(scenario="cn", backend="vmas", foo=1), "foo"),
        (dict(scenario="cn", backend="vmas", num_envs=0), "num_envs"),
        (dict(scenario="ka+", num_good=0), "num_good"),
        (dict(scenario="ka+", backend="vmas", num_adversaries=0), "num_adversaries"),
        (dict(scenario=mpe2_module_name("simple_formation"), backend="vmas"), "VMAS"),
        (dict(scenario="simple_nothing_v9"), "scenario"),
    ],
)
def test_bad_input_raises_value_error_naming_the_parameter(kwargs, word):
    with pytest.raises(ValueError, match=word):
        make_env(**kwargs)


def test_unknown_scenario_message_lists_names_and_mentions_mpe2_modules():
    with pytest.raises(ValueError) as err:
        resolve_scenario("cn++")
    msg = str(err.value)
    assert all(name in msg for name in NAMED) and "mpe2 module" in msg


def test_backend_message_lists_allowed_values():
    with pytest.raises(ValueError, match="'mpe2', 'vmas'"):
        make_env("cn", backend="VMAS ")


def test_missing_vmas_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "vmas", None)  # makes `import vmas` raise ImportError
    with pytest.raises(ImportError, match=r"pip install torchrl_mgspa\[vmas\]"):
        make_env("cn", backend="vmas", num_envs=2)
    assert cli_main(["envs", "cn", "--backend", "vmas"]) == 2


# ---------------------------------------------------------------------------------------------- CLI
def test_cli_json_lists_every_scenario_with_computed_sizes(capsys):
    assert cli_main(["envs", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = {r["name"]: r for r in doc["scenarios"]}
    assert list(rows) == NAMED
    for name, row in rows.items():
        assert row["mpe2_module"] == SCENARIOS[name].mpe2_module_name
        for backend in BACKENDS:
            groups = row["backends"][backend]["groups"]
            assert groups == {g: i.as_dict() for g, i in scenario_info(name, backend).items()}
    assert rows["pp+"]["backends"]["mpe2"]["groups"]["adversary"]["n_agents"] == 6


def test_cli_table_and_errors(capsys):
    assert cli_main(["envs", "--backend", "mpe2"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()[1:]
    assert {line.split()[0] for line in lines} == set(NAMED)
    assert all(line.split()[1] == "mpe2" for line in lines)
    assert cli_main(["envs", "nope"]) == 2
    assert "unknown scenario" in capsys.readouterr().err
