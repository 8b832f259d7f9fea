"""MCAPLogger: round trips of every method, schemas, crash safety (SIGKILL / SIGTERM / SIGINT), reading
truncated and segmented logs, trajectory decoding against mpe2's own world state."""

from __future__ import annotations

import base64
import os
import signal
import subprocess
import sys
import textwrap
import threading

import jsonschema
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_mgspa.loggers import (
    MCAPLogger,
    NotMCAPError,
    decode_positions,
    episode_record,
    episode_record_from_tensordict,
    episode_records_from_tensordict,
    get_logger,
    read_mcap,
    scene_update,
    schema_for_topic,
    trajectory_record,
    update_record,
    validate_record,
)

GROUPS = {"agent": ["agent_0", "agent_1"]}


def _ep(i: int) -> dict:
    return episode_record(
        episode=i, frames=25 * (i + 1), rewards={"agent_0": -1.0 - i, "agent_1": -2.0 * i},
        groups=GROUPS, perturbation_norms={"agent_0": [0.1, 0.3], "agent_1": [0.0, 0.2 * i]}, steps=25,
    )


# ----------------------------------------------------------------------------- round trips
def test_round_trip_every_method(tmp_path):
    with MCAPLogger("exp", tmp_path, validate=True) as lg:
        lg.log_config({"algorithm": "rmaac", "eps": 0.1, "nested": {"lr": [1e-3, 2e-3]}})
        for i in range(3):
            lg.log_episode(_ep(i))
            lg.log_update(update_record(update=i, frames=25 * (i + 1), losses={"loss_actor": torch.tensor(0.5 * i)},
                                        critic_values={"agent": 1.0}, grad_norms={"actor": 2.0}, learning_rates={"actor": 1e-3}))
        lg.log_episode(_ep(7), topic="/eval/episode")
        lg.log_scalar("loss/x", torch.tensor(1.25), step=4)
        lg.log_metrics({"a": torch.tensor(2.0), "b": 3}, step=5)
        data = torch.arange(100.0)
        lg.log_histogram("w", data, step=6, bins=4)
        lg.log_hparams({"lr": 1e-3, "batch": 1024})
        video = torch.randint(0, 256, (3, 3, 4, 5), dtype=torch.uint8)
        lg.log_video("render", video)
        lg.log_record("/rmaq/episode", {"episode": 0, "value_gap": 0.25}, flush=True)
        lg.log_record("/custom/thing", {"anything": [1, 2]})
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and run.end_status == "finished" and run.segments[0].summary_consistent
    assert run.config == {"algorithm": "rmaac", "eps": 0.1, "nested": {"lr": [1e-3, 2e-3]}}
    from importlib.metadata import version

    assert run.versions["torchrl"] == version("torchrl") and run.versions["mcap"] == version("mcap")
    assert set(run.versions) >= {"python", "torch", "torchrl", "tensordict", "mpe2"}
    eps = run.records("/train/episode")
    assert [e["episode"] for e in eps] == [0, 1, 2]
    for i, e in enumerate(eps):
        expected = _ep(i)
        assert {k: e[k] for k in expected} == expected  # JSON round-trips floats exactly
        assert isinstance(e["wall_time"], float)
    assert run.records("/eval/episode")[0]["episode"] == 7
    ups = run.records("/train/update")
    assert [u["losses"]["loss_actor"] for u in ups] == [0.0, 0.5, 1.0]
    assert ups[0]["learning_rates"] == {"actor": 1e-3}
    assert run.records("/scalar/loss/x") == [{"name": "loss/x", "value": 1.25, "step": 4}]
    assert run.records("/scalar/a")[0]["value"] == 2.0 and run.records("/scalar/b")[0]["step"] == 5
    h = run.records("/histogram/w")[0]
    assert h["counts"] == [25, 25, 25, 25] and h["count"] == 100 and h["min"] == 0.0 and h["max"] == 99.0
    assert run.records("/hparams") == [{"hparams": {"lr": 1e-3, "batch": 1024}}]
    frames = run.records("/video/render")
    assert len(frames) == 3
    for t, fr in enumerate(frames):
        got = np.frombuffer(base64.b64decode(fr["data"]), dtype=np.uint8).reshape(fr["height"], fr["width"], 3)
        assert np.array_equal(got, video[t].permute(1, 2, 0).numpy())
        validate_record(fr, "/video/render")
    assert run.records("/rmaq/episode") == [{"episode": 0, "value_gap": 0.25}]
    assert run.records("/custom/thing") == [{"anything": [1, 2]}]
    assert run.schemas["/custom/thing"]["additionalProperties"] is True
    # every message validates against the schema stored in the file itself, which Foxglove can parse
    for topic, msgs in run.messages.items():
        _assert_foxglove_parseable(run.schemas[topic], topic)
        for _, rec in msgs:
            jsonschema.validate(rec, run.schemas[topic])


def _assert_foxglove_parseable(schema: dict, path: str) -> None:
    """The rules of Foxglove's JSON-schema parser (foxglove/studio packages/mcap-support/src/
    parseJsonSchema.ts): every object has properties, every field one supported type, every array
    items of a supported type; strings may only be base64-encoded outside arrays."""
    assert schema.get("type") == "object", f"{path}: type {schema.get('type')!r}, Foxglove needs 'object'"
    assert isinstance(schema.get("properties"), dict), f"{path}: an object without properties"
    for name, field in schema["properties"].items():
        where = f"{path}.{name}"
        t = field.get("type")
        assert t in ("boolean", "string", "number", "integer", "object", "array"), f"{where}: unsupported type {t!r}"
        if t == "string":
            assert field.get("contentEncoding") in (None, "base64"), where
        elif t == "object":
            _assert_foxglove_parseable(field, where)
        elif t == "array":
            items = field.get("items")
            assert isinstance(items, dict), f"{where}: array without items"
            assert items.get("type") in ("boolean", "string", "number", "integer", "object"), f"{where}[]: {items.get('type')!r}"
            if items["type"] == "object":
                _assert_foxglove_parseable(items, where + "[]")
            if items["type"] == "string":
                assert items.get("contentEncoding") is None, where


def test_log_time_strictly_increasing_when_clock_goes_back(tmp_path):
    ticks = iter([1_000, 500, 500, 2_000, 1_500, 3_000] + list(range(10_000, 10_100)))
    with MCAPLogger("exp", tmp_path, clock=lambda: next(ticks)) as lg:
        for i in range(6):
            lg.log_scalar("x", float(i), step=i)
    times = read_mcap(tmp_path / "exp").log_times("/scalar/x")
    assert times[0] == 1_000 and all(b > a for a, b in zip(times, times[1:]))
    assert times[3] == 2_000 and times[5] == 3_000


def test_nan_written_as_null_and_bad_input_rejected(tmp_path):
    with MCAPLogger("exp", tmp_path) as lg:
        lg.log_update(update_record(update=0, frames=1, losses={"loss": float("nan"), "ok": 1.0}))
        with pytest.raises(ValueError, match="missing"):
            lg.log_episode({"episode": 0, "frames": 0, "reward": {}})
        with pytest.raises(ValueError, match="unknown keys"):
            lg.log_update({"update": 0, "frames": 0, "losses": {}, "lossez": 1})
        with pytest.raises(ValueError, match="topic must be one of"):
            lg.log_episode(_ep(0), topic="/rmaq/episode")
        with pytest.raises(ValueError, match="topic must be a string starting with '/'"):
            lg.log_record("no_slash", {})
        with pytest.raises(ValueError, match="video must have shape"):
            lg.log_video("v", torch.zeros(2, 5, 4, 4))
    assert read_mcap(tmp_path / "exp").records("/train/update")[0]["losses"] == {"loss": None, "ok": 1.0}
    with pytest.raises(RuntimeError, match="finished"):
        lg.log_scalar("x", 1.0)
    with pytest.raises(ValueError, match="flush_every"):
        MCAPLogger("e2", tmp_path, flush_every=0)
    with pytest.raises(ValueError, match="compression"):
        MCAPLogger("e2", tmp_path, compression="gzip")


def test_exception_in_with_block_closes_cleanly(tmp_path):
    with pytest.raises(KeyError):
        with MCAPLogger("exp", tmp_path) as lg:
            lg.log_episode(_ep(0))
            raise KeyError("boom")
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and run.end_status.startswith("exception KeyError") and len(run.episodes) == 1


def test_get_logger_factory(tmp_path):
    lg = get_logger("mcap", str(tmp_path), "exp", flush_every=3)
    assert isinstance(lg, MCAPLogger) and lg.path == tmp_path / "exp" / "log.mcap"
    lg.finish()
    from torchrl.record.loggers.csv import CSVLogger

    assert isinstance(get_logger("csv", str(tmp_path), "exp_csv"), CSVLogger)
    assert get_logger("", str(tmp_path), "x") is None
    with pytest.raises(ValueError, match="logger_type must be one of"):
        get_logger("wandbb", str(tmp_path), "x")


# ----------------------------------------------------------------------------- schemas
def test_schemas_accept_what_they_describe_and_reject_malformed():
    rec = _ep(1)
    validate_record(rec, "/train/episode")
    validate_record(update_record(update=0, frames=0, losses={"l": 1.0}), "/train/update")
    for bad in (
        {k: v for k, v in rec.items() if k != "team_reward"},  # missing required
        {**rec, "reward": {"agent_0": "high"}},  # wrong type
        {**rec, "episode": -1},  # out of range
        {**rec, "perturbation": {"agent_0": {"mean": 0.1}}},  # max missing
        {**rec, "typo_field": 1},  # unknown field
    ):
        with pytest.raises(jsonschema.ValidationError):
            validate_record(bad, "/train/episode")
    validate_record({"episode": 3, "q_gap": 0.1}, "/rmaq/episode")
    with pytest.raises(jsonschema.ValidationError):
        validate_record({"q_gap": 0.1}, "/rmaq/episode")
    assert schema_for_topic("/whatever/new")["additionalProperties"] is True
    for schema in (schema_for_topic(t) for t in ("/train/episode", "/train/update", "/eval/trajectory", "/eval/scene")):
        jsonschema.Draft202012Validator.check_schema(schema)


def test_episode_record_derived_fields():
    r = episode_record(episode=0, frames=10, rewards={"a_0": -2.0, "a_1": -4.0, "b_0": 1.0},
                       groups={"a": ["a_0", "a_1"], "b": ["b_0"]}, perturbation_norms={"a_0": [0.0, 0.2, 0.4]})
    assert r["team_reward"] == {"a": -3.0, "b": 1.0}  # MEAN over the group's agents
    assert r["state_adversary_reward"] == {"a_0": 2.0, "a_1": 4.0, "b_0": -1.0}
    assert r["perturbation"]["a_0"] == pytest.approx({"mean": 0.2, "max": 0.4})
    with pytest.raises(ValueError, match="without a reward"):
        episode_record(episode=0, frames=0, rewards={"a_0": 1.0}, groups={"a": ["a_0", "a_9"]})
    with pytest.raises(ValueError, match="perturbation_norm must be one of"):
        episode_record(episode=0, frames=0, rewards={"a_0": 1.0}, groups={"a": ["a_0"]}, perturbation_norm="l1")


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_episode_record_from_tensordict(norm):
    T, n, d = 5, 2, 3
    true = torch.randn(T, n, d)
    b = torch.randn(T, n, d) * 0.1
    reward = torch.randn(T, n, 1)
    td = TensorDict({"agent": {"observation": true + b, "true_observation": true},
                     "next": {"agent": {"reward": reward}}}, batch_size=[T])
    r = episode_record_from_tensordict(td, episode=2, frames=50, groups=["agent"], perturbation_norm=norm)
    ret = reward.sum(0).squeeze(-1)
    assert r["reward"] == pytest.approx({"agent_0": float(ret[0]), "agent_1": float(ret[1])})
    assert r["team_reward"]["agent"] == pytest.approx(float(ret.mean()))
    sizes = b.norm(dim=-1) if norm == "l2" else b.abs().amax(-1)
    assert r["perturbation"]["agent_1"]["max"] == pytest.approx(float(sizes[:, 1].max()), rel=1e-5)
    assert r["perturbation"]["agent_0"]["mean"] == pytest.approx(float(sizes[:, 0].mean()), rel=1e-5)
    assert r["steps"] == T and r["perturbation_norm"] == norm
    validate_record(r, "/train/episode")


# ----------------------------------------------------------------------------- trajectories
@pytest.mark.parametrize("scenario,kwargs", [("simple_spread", {"N": 3}), ("simple_tag", {})])
def test_decode_positions_matches_mpe2_world(scenario, kwargs):
    import importlib

    from torchrl_mgspa.envs.scenarios import mpe2_module_name

    scenario = mpe2_module_name(scenario)
    env = importlib.import_module(f"mpe2.{scenario}").parallel_env(continuous_actions=True, max_cycles=25, **kwargs)
    obs, _ = env.reset(seed=3)
    for _ in range(3):  # move away from the reset state
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    world = env.unwrapped.world
    names = list(env.possible_agents)
    truth = {a.name: a.state.p_pos for a in world.agents}
    landmarks = [lm for lm in world.landmarks if not getattr(lm, "boundary", False)]
    truth.update({f"landmark_{j}": lm.state.p_pos for j, lm in enumerate(landmarks)})
    for observer in names:
        pos = decode_positions(obs[observer], scenario=scenario, observer=observer, agent_names=names)
        assert set(pos) == set(truth)
        for e, p in pos.items():
            np.testing.assert_allclose(p, truth[e], atol=1e-5)
    env.close()

    # perceived positions: shift agent_0's perceived self position by b (obs[2:4] += b): it then
    # believes it is at pos + b and every other entity, seen relative to itself, also moves by b
    b = np.array([0.3, -0.2])
    pert = {a: np.array(o, dtype=np.float64) for a, o in obs.items()}
    pert[names[0]][2:4] += b
    rec = trajectory_record(episode=0, step=3, scenario=scenario, agent_names=names, true_obs=obs, perceived_obs=pert)
    validate_record(rec, "/eval/trajectory")
    for e, p in rec["perceived"][names[0]].items():
        assert p["x"] == pytest.approx(truth[e][0] + b[0], abs=1e-5) and p["y"] == pytest.approx(truth[e][1] + b[1], abs=1e-5)
    assert rec["perceived"][names[1]][names[0]]["x"] == pytest.approx(truth[names[0]][0], abs=1e-5)
    validate_record(scene_update(rec, timestamp_ns=123), "/eval/scene")


def test_trajectory_generic_fallback_is_labelled(tmp_path):
    obs = {"speaker_0": np.array([1.0, 2.0, 3.0]), "listener_0": np.array([4.0, 5.0])}
    rec = trajectory_record(episode=0, step=0, scenario="simple_speaker_listener_v4", agent_names=list(obs),
                            true_obs=obs, perceived_obs=obs)
    assert "NOT positions" in rec["layout"] and "speaker_0:obs[0:2]" in rec["true"]
    with MCAPLogger("exp", tmp_path, validate=True) as lg:
        lg.log_trajectory(rec)
    run = read_mcap(tmp_path / "exp")
    assert run.records("/eval/trajectory") == [rec]
    for topic in ("/eval/trajectory", "/eval/scene"):
        _assert_foxglove_parseable(run.schemas[topic], topic)
        for r in run.records(topic):
            jsonschema.validate(r, run.schemas[topic])
    assert run.records("/eval/scene")[0]["entities"][0]["id"] == "true"
    with pytest.raises(ValueError, match="scenario must be one of"):
        decode_positions([0.0] * 6, scenario="simple_push", observer="a", agent_names=["a"])


# ----------------------------------------------------------------------------- reading damaged / segmented
def test_truncated_file_recovers_every_flushed_episode(tmp_path):
    lg = MCAPLogger("exp", tmp_path, flush_every=1000)
    sizes = []
    for i in range(6):
        for u in range(3):  # unflushed update records inside the episode's chunk
            lg.log_update(update_record(update=3 * i + u, frames=i, losses={"l": float(u)}))
        lg.log_episode(_ep(i))
        sizes.append(lg._file.tell())
    lg.finish()
    data = (tmp_path / "exp" / "log.mcap").read_bytes()
    for k, size in enumerate(sizes):
        for cut in (size, size + 7, (sizes[k + 1] - 1) if k + 1 < len(sizes) else len(data) - 1):
            p = tmp_path / f"cut_{k}_{cut}.mcap"
            p.write_bytes(data[:cut])
            run = read_mcap(p)
            assert not run.clean_close and run.segments[0].bytes_read <= cut
            assert [e["episode"] for e in run.episodes][: k + 1] == list(range(k + 1))
            assert len(run.records("/train/update")) >= 3 * (k + 1)
            assert run.episodes[k] == read_mcap(tmp_path / "exp").episodes[k]
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and len(run.episodes) == 6 and run.segments[0].bytes_read == len(data)
    # a kill can cut the file anywhere: every cut point reads without error and gives a prefix of the
    # episodes holding every episode whose flush ended before the cut (plus possibly the next one,
    # whose chunk is complete while the message index after it is not)
    p = tmp_path / "cut.mcap"
    for cut in range(len(b"\x89MCAP0\r\n"), len(data), 23):
        p.write_bytes(data[:cut])
        eps = read_mcap(p).episodes
        flushed = sum(size <= cut for size in sizes)
        assert eps == run.episodes[: len(eps)] and flushed <= len(eps) <= flushed + 1, cut


def test_not_mcap_files(tmp_path):
    for content in (b"", b"hello world, not mcap", b"\x89MCAP"):
        p = tmp_path / "x.mcap"
        p.write_bytes(content)
        with pytest.raises(NotMCAPError, match="not an MCAP file"):
            read_mcap(p)
    with pytest.raises(ValueError, match="no such file"):
        read_mcap(tmp_path / "missing.mcap")


def test_segments_read_as_one_run(tmp_path):
    for seg in range(3):
        with MCAPLogger("exp", tmp_path) as lg:
            lg.log_config({"segment": seg})
            for i in range(2):
                lg.log_episode(_ep(2 * seg + i))
    files = sorted((tmp_path / "exp").glob("log*.mcap"))
    assert [f.name for f in files] == ["log-001.mcap", "log-002.mcap", "log.mcap"]
    for source in (tmp_path / "exp", list(reversed(files))):
        run = read_mcap(source)
        assert [e["episode"] for e in run.episodes] == list(range(6))
        assert [s.segment_index for s in run.segments] == [0, 1, 2]
        assert run.config == {"segment": 2} and run.clean_close
    (tmp_path / "exp" / "log-003.mcap").write_bytes(b"")  # a process killed before writing its header
    run = read_mcap(tmp_path / "exp")
    assert len(run.episodes) == 6 and not run.clean_close and "empty file" in run.segments[-1].error


def test_path_option_never_overwrites(tmp_path):
    p = tmp_path / "x.mcap"
    MCAPLogger("e", tmp_path, path=p).finish()
    with pytest.raises(ValueError, match="never overwrites"):
        MCAPLogger("e", tmp_path, path=p)


# ----------------------------------------------------------------------------- signals and crashes
_CHILD = textwrap.dedent(
    """
    import sys, time
    from torchrl_mgspa.loggers import MCAPLogger, episode_record, update_record
    lg = MCAPLogger("exp", sys.argv[1], flush_every=10_000)
    lg.log_config({"child": True})
    i = 0
    try:
        while True:
            for u in range(5):  # never flushed by themselves: only the episode boundary flushes
                lg.log_update(update_record(update=5 * i + u, frames=25 * i, losses={"l": float(u)}))
            lg.log_episode(episode_record(episode=i, frames=25 * (i + 1), rewards={"agent_0": -0.5 * i},
                                          groups={"agent": ["agent_0"]}))
            print(f"flushed {i + 1}", flush=True)
            i += 1
            time.sleep(0.002)
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        sys.exit(0)
    """
)


def _spawn(tmp_path):
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True)


def _wait_flushed(proc, n: int) -> int:
    last = 0
    for line in proc.stdout:
        if line.startswith("flushed"):
            last = int(line.split()[1])
            if last >= n:
                return last
    raise AssertionError(f"child exited before flushing {n} episodes (rc={proc.wait()})")


def _check_episodes(run, at_least: int):
    eps = run.episodes
    assert len(eps) >= at_least
    assert [e["episode"] for e in eps] == list(range(len(eps)))
    assert all(e["reward"]["agent_0"] == -0.5 * e["episode"] for e in eps)


def test_sigkill_keeps_every_flushed_episode(tmp_path):
    proc = _spawn(tmp_path)
    n = _wait_flushed(proc, 20)
    proc.kill()
    proc.wait(timeout=20)
    run = read_mcap(tmp_path / "exp")
    assert not run.clean_close and run.end_status is None
    _check_episodes(run, n)
    assert len(run.records("/train/update")) >= 5 * n
    assert run.config == {"child": True}


def test_sigterm_closes_cleanly_then_terminates(tmp_path):
    proc = _spawn(tmp_path)
    n = _wait_flushed(proc, 5)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == -signal.SIGTERM  # the default action still runs after finish()
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and run.end_status == "signal SIGTERM" and run.segments[0].summary_consistent
    _check_episodes(run, n)


def test_sigint_closes_cleanly_and_raises_keyboardinterrupt(tmp_path):
    proc = _spawn(tmp_path)
    n = _wait_flushed(proc, 5)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=20)[0]
    assert proc.returncode == 0 and "interrupted" in out
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and run.end_status == "signal SIGINT"
    _check_episodes(run, n)


def test_atexit_finishes_an_unclosed_logger(tmp_path):
    code = "import sys; from torchrl_mgspa.loggers import MCAPLogger, episode_record as e\n" \
           "lg = MCAPLogger('exp', sys.argv[1]); lg.log_episode(e(episode=0, frames=1, rewards={'a_0': 1.0}, groups={'a': ['a_0']}))"
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True, timeout=60)
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and run.end_status == "atexit" and len(run.episodes) == 1


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signal handlers need the main thread")
def test_previous_handler_chained_and_restored(tmp_path):
    calls = []

    def mine(signum, frame):
        calls.append(signum)

    old = signal.signal(signal.SIGTERM, mine)
    try:
        lg = MCAPLogger("exp", tmp_path)
        assert signal.getsignal(signal.SIGTERM) == lg._on_signal
        os.kill(os.getpid(), signal.SIGTERM)
        assert calls == [signal.SIGTERM] and lg.closed
        assert signal.getsignal(signal.SIGTERM) is mine
        lg2 = MCAPLogger("exp2", tmp_path)
        lg2.finish()
        assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGTERM, old)
    assert read_mcap(tmp_path / "exp").end_status == "signal SIGTERM"


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signal handlers need the main thread")
def test_signal_during_write_is_deferred(tmp_path):
    calls = []
    old = signal.signal(signal.SIGTERM, lambda s, f: calls.append(s))
    try:
        lg = MCAPLogger("exp", tmp_path)
        real_add = lg._writer.add_message

        def add_and_signal(*a, **k):  # the signal arrives while a message is being written
            lg._on_signal(signal.SIGTERM, None)
            assert not lg.closed  # deferred: no footer in the middle of a record
            return real_add(*a, **k)

        lg._writer.add_message = add_and_signal
        lg.log_episode(_ep(0))
        assert lg.closed and calls == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, old)
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and len(run.episodes) == 1


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signal handlers need the main thread")
def test_signal_during_finish_waits_for_the_footer(tmp_path):
    calls = []
    old = signal.signal(signal.SIGTERM, lambda s, f: calls.append(s))
    try:
        lg = MCAPLogger("exp", tmp_path)
        lg.log_episode(_ep(0))
        real_finish = lg._writer.finish

        def finish_interrupted():
            lg._on_signal(signal.SIGTERM, None)  # arrives while the summary is being written
            assert calls == []
            return real_finish()

        lg._writer.finish = finish_interrupted
        lg.finish()
        assert calls == [signal.SIGTERM]  # re-delivered to the previous handler afterwards
    finally:
        signal.signal(signal.SIGTERM, old)
    run = read_mcap(tmp_path / "exp")
    assert run.clean_close and run.end_status == "finished"


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signal handlers need the main thread")
def test_ignored_signal_stays_ignored(tmp_path):
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        lg = MCAPLogger("exp", tmp_path)
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
        os.kill(os.getpid(), signal.SIGINT)
        lg.log_episode(_ep(0))  # still open
        lg.finish()
    finally:
        signal.signal(signal.SIGINT, old)
    assert len(read_mcap(tmp_path / "exp").episodes) == 1


def test_trajectory_record_from_tensordict_matches_dict_version():
    import importlib

    from torchrl_mgspa.envs.scenarios import mpe2_module_name
    from torchrl_mgspa.loggers import trajectory_record_from_tensordict

    cn = mpe2_module_name("simple_spread")
    env = importlib.import_module(f"mpe2.{cn}").parallel_env(continuous_actions=True, max_cycles=25, N=3)
    obs, _ = env.reset(seed=1)
    env.close()
    names = list(env.possible_agents)
    true = torch.stack([torch.as_tensor(obs[a]) for a in names])
    pert = true + 0.05 * torch.randn_like(true)
    td = TensorDict({"agent": {"observation": pert, "true_observation": true}}, batch_size=[])
    got = trajectory_record_from_tensordict(td, episode=1, step=2, scenario=cn, groups=["agent"])
    want = trajectory_record(episode=1, step=2, scenario=cn, agent_names=names,
                             true_obs={a: true[i].numpy() for i, a in enumerate(names)},
                             perceived_obs={a: pert[i].numpy() for i, a in enumerate(names)})
    assert got == want and got["perceived"]["agent_0"] != got["true"]


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_episode_records_of_a_batch_equal_the_per_episode_records(norm):
    """A vectorised batch's records, built in one pass, are exactly the per-episode ones: returns,
    team rewards and perturbation summaries to the last bit, episode numbers in order."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(3)
    E, T = 5, 7
    td = TensorDict({
        ("next", "agent", "reward"): torch.randn(E, T, 3, 1, generator=g),
        ("next", "adversary", "reward"): torch.randn(E, T, 1, 1, generator=g),
        ("agent", "observation"): torch.randn(E, T, 3, 4, generator=g),
        ("agent", "true_observation"): torch.randn(E, T, 3, 4, generator=g),
    }, [E, T])
    groups = ["adversary", "agent"]
    batch = episode_records_from_tensordict(td, first_episode=10, frames=99, groups=groups, perturbation_norm=norm)
    assert [r["episode"] for r in batch] == list(range(10, 10 + E))
    for k, rec in enumerate(batch):
        ep = td[k]
        ref = {"reward": {}, "perturbation": {}}
        for grp in groups:
            r = ep.get(("next", grp, "reward")).reshape(T, -1).double().sum(0).tolist()
            ref["reward"].update({f"{grp}_{i}": v for i, v in enumerate(r)})
        d = (ep.get(("agent", "observation")) - ep.get(("agent", "true_observation"))).double()
        size = d.norm(dim=-1) if norm == "l2" else d.abs().amax(dim=-1)
        for i, (m, mx) in enumerate(zip(size.mean(0).tolist(), size.amax(0).tolist())):
            ref["perturbation"][f"agent_{i}"] = {"mean": m, "max": mx}
        assert rec["reward"] == ref["reward"]
        assert rec["perturbation"] == ref["perturbation"]
        assert rec == episode_record_from_tensordict(ep, episode=10 + k, frames=99, groups=groups, perturbation_norm=norm)
    with pytest.raises(ValueError, match="batch shape"):
        episode_records_from_tensordict(td[0], first_episode=0, frames=0, groups=groups)
