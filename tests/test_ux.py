"""What a user meets (issue 21): per-team summaries, the trained-vs-untrained test after training, help
texts with their defaults, one-line errors, quiet broken pipes, scenario names, plots and warnings."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import pytest

from torchrl_mgspa.cli import build_parser, main
from torchrl_mgspa.cli.inspect import figure, smoothing_window
from torchrl_mgspa.loggers import MCAPLogger, episode_record, read_mcap
from torchrl_mgspa.training import TrainConfig
from torchrl_mgspa.training.trainer import Trainer

SMALL = ["--episodes", "4", "--warmup-frames", "50", "--batch-size", "32", "--iterations", "2", "--hidden", "16",
         "--buffer-size", "2000", "--frames-per-update", "50", "--no-progress"]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


# ---------------------------------------------------------------------------- --help and --version
def test_every_flag_has_help_and_shows_its_default_once():
    for name, sub in _subparsers(build_parser()).items():
        text = sub.format_help()
        assert "(default: None)" not in text, name
        fmt = sub._get_formatter()
        for a in sub._actions:
            if isinstance(a, argparse._HelpAction) or not a.option_strings:
                continue
            assert a.help, f"mgspa {name} {a.option_strings[0]} has no help"
            shown = fmt._get_help_string(a) % {"default": a.default}
            assert shown.lower().count("default") <= 1, (name, a.option_strings, shown)
            if a.default not in (None, False, argparse.SUPPRESS) and not isinstance(a, argparse._StoreTrueAction):
                assert "default" in shown.lower(), (name, a.option_strings, shown)
    train = _subparsers(build_parser())["train"].format_help()
    for flag, default in (("--batch-size", "1024"), ("--warmup-frames", "25600"), ("--algo", "rmaac"),
                          ("--num-envs", "1"), ("--lr", "0.01"), ("--test-episodes", "100")):
        body = train[train.index("options:"):]
        entry = body[body.index(f"\n  {flag} "):].split("\n  -")[1]
        assert f"(default: {default})" in " ".join(entry.split()), flag


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith("mgspa (torchrl_mgspa) ")


# ---------------------------------------------------------------------------- one-line errors
def _small_log(tmp_path, *, frames_per_episode=25, per_batch=1, n=12, perturbation=True, groups=None):
    groups = groups or {"adversary": ["adversary_0"], "agent": ["agent_0", "agent_1"]}
    lg = MCAPLogger("exp", tmp_path)
    lg.log_config({"algo": "maddpg", "scenario": "pd"})
    for i in range(n):
        frames = frames_per_episode * per_batch * (i // per_batch + 1)
        rewards = {a: float(i if g == "adversary" else -i) for g, names in groups.items() for a in names}
        lg.log_episode(episode_record(episode=i, frames=frames, rewards=rewards, groups=groups,
                                      perturbation_norms={a: [0.1, 0.2] if perturbation else [0.0, 0.0]
                                                          for a in rewards}))
    lg.finish()
    return tmp_path / "exp"


# Every output-path flag of every subcommand. A path below a regular file can never be created, not
# even by root (for whom chmod denies nothing), so it stands for "unwritable" on any machine.
def _unwritable_outputs(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    below = blocker / "sub"
    run = tmp_path / "run"  # enough of a run for eval to reach its output checks
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "old.mcap").write_bytes(b"")
    read_only_run = tmp_path / "ro-run"  # its default log directory RUN/eval cannot be made
    read_only_run.mkdir()
    (read_only_run / "config.json").write_text("{}")
    (read_only_run / "eval").write_text("a file where the eval logs go")
    log = _small_log(tmp_path / "logs")
    return {
        "train --out": (["train", "--out", str(below / "run"), *SMALL], "--out", below / "run"),
        "train --out (a file)": (["train", "--out", str(blocker), *SMALL], "--out", blocker),
        "eval --log": (["eval", str(run), "--log", str(below / "x.mcap")], "--log", below / "x.mcap"),
        "eval --log (exists)": (["eval", str(run), "--log", str(run / "old.mcap")], "--log", run / "old.mcap"),
        "eval (default log)": (["eval", str(read_only_run)], "--log", read_only_run / "eval"),
        "rmaq --out": (["rmaq", "--out", str(below / "d")], "--out", below / "d"),
        "inspect --csv": (["inspect", str(log), "--csv", str(below / "x.csv")], "--csv", below / "x.csv"),
        "inspect --plot": (["inspect", str(log), "--plot", str(below / "x.png")], "--plot", below / "x.png"),
        "inspect --plot (a directory)": (["inspect", str(log), "--plot", str(tmp_path)], "--plot", tmp_path),
        "bench --out": (["bench", "--out", str(below / "b"), "--train-episodes", "1"], "--out", below / "b"),
        "bench --out (a file)": (["bench", "--out", str(blocker)], "--out", blocker),
        "bench --results-md": (["bench", "--profile", "core", "--out", str(tmp_path / "store"), "--report-only",
                                "--results-md", str(below / "r.md")], "--results-md", below / "r.md"),
    }


UNWRITABLE_CASES = ["train --out", "train --out (a file)", "eval --log", "eval --log (exists)", "eval (default log)",
                    "rmaq --out", "inspect --csv", "inspect --plot", "inspect --plot (a directory)", "bench --out",
                    "bench --out (a file)", "bench --results-md"]


@pytest.mark.parametrize("case", UNWRITABLE_CASES)
def test_unwritable_output_path_is_one_line_naming_the_flag_exit_2(tmp_path, capsys, monkeypatch, case):
    import torchrl_mgspa.training.trainer as trainer_mod

    def no_training(*a, **kw):
        raise AssertionError("training started before the output path was checked")

    monkeypatch.setattr(trainer_mod.Trainer, "__init__", no_training)
    cases = _unwritable_outputs(tmp_path)
    assert sorted(cases) == sorted(UNWRITABLE_CASES)
    argv, flag, path = cases[case]
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert err.startswith(f"mgspa: error: {flag}: cannot write {path}: "), err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # nothing was made


def test_unwritable_train_out_exits_2_in_a_real_process_before_the_training_stack(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code = ("import sys; from torchrl_mgspa.cli import main; rc = main(sys.argv[1:]); "
            "print('trainer imported' if 'torchrl_mgspa.training.trainer' in sys.modules else 'no trainer'); "
            "sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, "train", "--out", str(blocker / "run"), *SMALL],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr == f"mgspa: error: --out: cannot write {blocker / 'run'}: Not a directory ({blocker} is not a directory)\n"
    assert r.stdout.strip() == "no trainer"


def test_output_checks_accept_writable_paths_and_leave_nothing_behind(tmp_path):
    from torchrl_mgspa.cli.paths import check_dir, check_file

    (tmp_path / "kept.csv").write_text("a,b\n")
    check_file("--csv", tmp_path / "kept.csv")  # an existing file may be overwritten where allowed ...
    with pytest.raises(Exception, match="the file exists"):
        check_file("--log", tmp_path / "kept.csv", overwrite=False)  # ... a log never is
    check_file("--log", tmp_path / "new" / "deeper" / "x.mcap")  # missing directories are made by the writer
    with pytest.raises(Exception, match="does not exist"):
        check_file("--csv", tmp_path / "new" / "x.csv", parents=False)
    check_dir("--out", tmp_path / "run" / "nested")
    check_dir("--out", tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.csv"]  # no probe file, no directory
    assert (tmp_path / "kept.csv").read_text() == "a,b\n"


@pytest.mark.parametrize("flag", ["--plot", "--csv"])
def test_inspect_output_in_a_missing_directory_is_one_line_exit_2(tmp_path, capsys, flag):
    run = _small_log(tmp_path)
    assert main(["inspect", str(run), flag, str(tmp_path / "missing" / "x.out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"mgspa: error: {flag}: cannot write ") and "does not exist" in err


def test_inspect_into_a_closed_pipe_exits_quietly(tmp_path):
    run = _small_log(tmp_path)
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first write, as after `| head` has had its lines
    try:
        p = subprocess.run([sys.executable, "-m", "torchrl_mgspa.cli", "inspect", str(run)], stdout=w,
                           stderr=subprocess.PIPE, timeout=120)
    finally:
        os.close(w)
    assert p.returncode == 0
    assert b"Traceback" not in p.stderr and b"BrokenPipe" not in p.stderr


def test_state_perturbation_with_a_bare_set_names_the_parameter():
    from torchrl_mgspa.perturbations import PerturbationSet
    from torchrl_mgspa.transforms import StatePerturbation

    with pytest.raises(ValueError, match=r"psets must map each group to its PerturbationSet.*got a PerturbationSet"):
        StatePerturbation(PerturbationSet(0.5), attack="uniform")


# ---------------------------------------------------------------------------- scenario names
def test_scenario_names_are_stored_canonical(tmp_path):
    assert TrainConfig(scenario="CN").scenario == "cn"
    assert TrainConfig(scenario=" Pp+ ").scenario == "pp+"
    assert TrainConfig(scenario="CN") == TrainConfig(scenario="cn")


def test_unknown_scenario_lists_the_backends_names():
    with pytest.raises(ValueError) as e:
        TrainConfig(scenario="nosuch")
    assert "cn" in str(e.value) and "simple_crypto_v3" in str(e.value)
    pytest.importorskip("vmas")
    with pytest.raises(ValueError) as e:
        TrainConfig(scenario="nosuch", backend="vmas")
    assert "backend 'vmas'" in str(e.value) and "navigation" in str(e.value) and "balance" in str(e.value)
    with pytest.raises(ValueError, match="is a VMAS scenario: add --backend vmas"):
        TrainConfig(scenario="navigation")


def test_vmas_only_scenarios_are_reachable(tmp_path):
    pytest.importorskip("vmas")
    from torchrl_mgspa.envs import make_env

    env = make_env("Navigation", backend="vmas", num_envs=2, seed=0)
    assert env.rollout(2).batch_size == (2, 2)
    out = tmp_path / "nav"
    assert main(["train", "--algo", "maddpg", "--backend", "vmas", "--scenario", "navigation", "--num-envs", "2",
                 *SMALL, "--test-episodes", "2", "--out", str(out), "--json"]) == 0
    assert json.loads((out / "config.json").read_text())["scenario"] == "navigation"


# ---------------------------------------------------------------------------- summaries per team
def test_train_summary_and_progress_bar_are_per_team_on_a_mixed_scenario(tmp_path, capsys):
    out = tmp_path / "pd"
    cfg = TrainConfig(algo="maddpg", scenario="pd", episodes=6, warmup_frames=50, batch_size=32, iterations=2,
                      hidden=16, buffer_size=2000, frames_per_update=50)
    summary = Trainer(cfg, out, progress=True).run()
    bar = capsys.readouterr().err
    assert "adversary=" in bar and "agent=" in bar and "reward=" not in bar
    st = summary["team_reward"]
    assert set(st["last_mean"]) == {"adversary", "agent"} and st["last_k"] == 6
    eps = read_mcap(out).episodes
    for g in ("adversary", "agent"):
        assert st["last_mean"][g] == pytest.approx(sum(e["team_reward"][g] for e in eps) / 6)
    # inspect names and computes the same statistic
    assert main(["inspect", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["last_k"] == 6 and s["last_mean_team_reward"] == pytest.approx(st["last_mean"])
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "team reward, mean of the last 6 episodes: adversary=" in text
    assert "team reward, final episode:" in text


def test_cli_summary_prints_each_team_and_never_their_mean(tmp_path, capsys):
    out = tmp_path / "pd"
    assert main(["train", "--algo", "maddpg", "--scenario", "pd", *SMALL, "--test-episodes", "3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "team adversary:" in text and "team agent:" in text
    assert "mean team reward" not in text
    assert "team adversary" in text.split("test reward per team")[1] and "untrained policy" in text


# ---------------------------------------------------------------------------- the test after training
def test_readme_main_command_prints_the_trained_vs_untrained_comparison(tmp_path, capsys):
    """The README's main command, as written, at a size CI affords (fewer episodes and test episodes)."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.findall(r"```bash\n(.*?)```", readme, re.S)[0]
    cmd = next(c.strip() for c in block.split("&&") if c.strip().startswith("mgspa train"))
    argv = cmd.split()[1:]
    assert argv[:argv.index("--out")].count("--algo") == 1 and "rmaac" in argv
    small = {"--episodes": "6", "--warmup-frames": "50", "--test-episodes": "4"}
    for flag, value in small.items():
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    argv[argv.index("--out") + 1] = str(tmp_path / "quickstart")
    argv += ["--batch-size", "32", "--iterations", "2", "--no-progress"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    head = next(i for i, l in enumerate(lines) if l.startswith("test reward per team"))
    assert "4 episodes per cell on the same test seeds" in lines[head]
    assert "clean" in lines[head + 1] and "under the run's state adversaries" in lines[head + 1]
    for label in ("trained policy", "untrained policy", "trained − untrained"):
        row = next(l for l in lines[head:] if l.strip().startswith(label))
        assert row.count("±") == 2, row
    summary = json.loads((tmp_path / "quickstart" / "summary.json").read_text())
    t = summary["test"]["teams"]["agent"]
    for row in ("trained_clean", "untrained_clean", "trained_attacked", "untrained_attacked"):
        assert t[row]["se"] >= 0
    assert t["diff_clean"]["mean"] == pytest.approx(t["trained_clean"]["mean"] - t["untrained_clean"]["mean"])
    # the untrained networks are those the run started from: same config, no update
    assert (tmp_path / "quickstart" / "untrained" / "weights.pt").is_file()


def test_untrained_networks_are_the_ones_training_started_from(tmp_path):
    import torch

    from torchrl_mgspa.evaluation.comparison import write_untrained
    from torchrl_mgspa.training.checkpoint import load_weights

    cfg = TrainConfig(algo="maddpg", scenario="cn", episodes=1, warmup_frames=10_000, batch_size=8, buffer_size=100)
    out = tmp_path / "run"
    Trainer(cfg, out).run()  # no update round: the checkpoint holds the initial networks
    from torchrl_mgspa.training.checkpoint import load_checkpoint

    ckpt = load_checkpoint(out / "checkpoint.pt")["loss"]
    w = load_weights(write_untrained(out) / "weights.pt")["loss"]
    assert w and all(torch.equal(w[k], ckpt[k]) for k in w)


def test_run_without_updates_warns_in_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--algo", "maddpg", "--scenario", "cn", "--episodes", "2", "--batch-size", "8",
                 "--buffer-size", "100", "--no-progress", "--test-episodes", "0", "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    warn = [l for l in err if l.startswith("mgspa: warning:")]
    assert len(warn) == 1 and "0 update rounds" in warn[0] and "--warmup-frames 25600" in warn[0]
    assert "1024 episodes" in warn[0] or "at least 1024" in warn[0]


def test_eval_progress_bar_when_asked_and_never_in_json(tmp_path, capsys):
    out = tmp_path / "run"
    Trainer(TrainConfig(algo="maddpg", scenario="cn", episodes=1, warmup_frames=10_000, batch_size=8,
                        buffer_size=100), out).run()
    assert main(["eval", str(out), "--episodes", "3", "--progress"]) == 0
    assert "test (none)" in capsys.readouterr().err
    assert main(["eval", str(out), "--episodes", "3", "--progress", "--json"]) == 0
    captured = capsys.readouterr()
    assert "test (none)" not in captured.err
    json.loads(captured.out)


# ---------------------------------------------------------------------------- plots
def test_plot_smoothing_window_is_named_and_short_runs_are_smoothed(tmp_path):
    run = read_mcap(_small_log(tmp_path, n=40))
    fig = figure(run)
    labels = [l.get_label() for l in fig.axes[0].get_lines()]
    assert smoothing_window(40) == 4
    assert "adversary (train, running mean of 4 episodes)" in labels


def test_plot_has_one_point_per_batch_with_vectorised_envs(tmp_path):
    run = read_mcap(_small_log(tmp_path, n=32, per_batch=8))
    fig = figure(run)
    for line in fig.axes[0].get_lines():
        x = list(line.get_xdata())
        assert len(x) == 4 and x == sorted(set(x)), line.get_label()


def test_plot_has_no_perturbation_panel_without_state_adversaries(tmp_path):
    assert len(figure(read_mcap(_small_log(tmp_path / "a", perturbation=False))).axes) == 1
    assert len(figure(read_mcap(_small_log(tmp_path / "b", perturbation=True))).axes) == 2


def test_rmaq_log_is_summarised_and_plotted(tmp_path, capsys):
    lg = MCAPLogger("rmaq", tmp_path)
    for i in range(5):
        lg.log_record("/rmaq/episode", {"episode": i, "return": float(i), "delta": 1.0 / (i + 1)}, flush=True)
    lg.finish()
    assert main(["inspect", str(tmp_path / "rmaq")]) == 0
    text = capsys.readouterr().out
    assert "RMAQ episodes (/rmaq/episode): 5" in text and "frames None" not in text
    assert main(["inspect", str(tmp_path / "rmaq"), "--plot", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 0


# ---------------------------------------------------------------------------- frozen copies in workers
def _unpickle_in_child(data, queue):
    import pickle
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pickle.loads(data)
    queue.put([str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)])


@pytest.mark.parametrize("shared", [False, True])
def test_state_adversary_copied_into_a_worker_warns_unless_shared(shared):
    import multiprocessing
    import pickle

    from torchrl_mgspa.modules import StateAdversary
    from torchrl_mgspa.perturbations import PerturbationSet

    adv = StateAdversary(PerturbationSet(0.5, n_agents=2, obs_dim=4), group="agent", n_agents=2, obs_dim=4)
    if shared:
        from multiprocessing.reduction import ForkingPickler

        adv.share_memory()
        data = bytes(ForkingPickler.dumps(adv))
    else:
        data = pickle.dumps(adv)
    if not shared:  # in this (parent) process: no warning (shared bytes can be unpickled only once)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            pickle.loads(data)
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_unpickle_in_child, args=(data, q))
    p.start()
    msgs = q.get(timeout=120)
    p.join(timeout=60)
    frozen = [m for m in msgs if "copied by value into worker process" in m]
    assert bool(frozen) is not shared, msgs
    if frozen:
        assert "SharedAdversaryEnvFactory" in frozen[0]



def test_logging_md_mcap_only_reader_snippet_runs(tmp_path, capsys):
    import re
    from pathlib import Path

    run = _small_log(tmp_path, n=3)
    text = (Path(__file__).resolve().parents[1] / "docs" / "logging.md").read_text()
    block = re.search(r"### Reading a log with the `mcap` library alone.*?```python\n(.*?)```", text, re.S).group(1)
    exec(compile(block.replace("runs/quickstart/log.mcap", str(run / "log.mcap")), "logging.md", "exec"), {})
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3
    assert [int(l.split()[1]) for l in lines] == [1, 2, 3]  # per-channel sequence numbers
