"""`mgspa inspect`: output on a known file matches what was written; CSV, plot, truncated and non-MCAP input."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from torchrl_mgspa.cli import main
from torchrl_mgspa.loggers import MCAPLogger, episode_record, update_record

CONFIG = {"algorithm": "rmaac", "scenario": "pp", "eps": 0.1}
GROUPS = {"adversary": ["adversary_0", "adversary_1"], "agent": ["agent_0"]}
N_EP, N_UP = 12, 7


def _team(i: int) -> dict:
    # agent team improves then dips: best != final
    return {"adversary": float(i), "agent": float(-((i - 8) ** 2))}


def _write(run_dir, *, finish=True):
    lg = MCAPLogger("exp", run_dir)
    lg.log_config(CONFIG)
    for i in range(N_EP):
        t = _team(i)
        rewards = {"adversary_0": t["adversary"] - 1, "adversary_1": t["adversary"] + 1, "agent_0": t["agent"]}
        lg.log_episode(episode_record(episode=i, frames=100 * (i + 1), rewards=rewards, groups=GROUPS,
                                      perturbation_norms={a: [0.01 * i, 0.02 * i] for a in rewards}))
    for u in range(N_UP):
        lg.log_update(update_record(update=u, frames=100 * u, losses={"loss_actor": 0.1 * u, "loss_qvalue": 1.0}))
    lg.log_episode(episode_record(episode=0, frames=1200, rewards={"adversary_0": 0.0, "adversary_1": 0.0, "agent_0": -3.0},
                                  groups=GROUPS), topic="/eval/episode")
    if finish:
        lg.finish()
    return lg


@pytest.fixture()
def logfile(tmp_path):
    _write(tmp_path)
    return tmp_path / "exp" / "log.mcap"


def _json(capsys, *args):
    assert main(["inspect", *map(str, args), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_matches_what_was_written(logfile, capsys):
    s = _json(capsys, logfile)
    assert s["episode_count"] == N_EP and s["eval_episode_count"] == 1 and s["update_count"] == N_UP
    assert s["clean_close"] is True and s["end_status"] == "finished"
    assert s["channels"] == {"/eval/episode": 1, "/train/episode": N_EP, "/train/update": N_UP}
    assert s["config"] == CONFIG
    assert s["final_team_reward"] == _team(N_EP - 1)
    assert s["best_team_reward"] == {"adversary": float(N_EP - 1), "agent": 0.0}  # agent best at episode 8
    assert s["final_frames"] == 100 * N_EP
    assert s["bytes_read"] == s["bytes_total"] == logfile.stat().st_size
    assert s["versions"]["mcap"]
    # the run directory gives the same answer as the file
    assert _json(capsys, logfile.parent)["channels"] == s["channels"]


def test_text_summary(logfile, capsys):
    assert main(["inspect", str(logfile)]) == 0
    out = capsys.readouterr().out
    assert "closed cleanly" in out and f"train episodes: {N_EP}" in out and "/train/update" in out
    assert "agent=0.000" in out  # best agent team reward


def test_truncated_file_reported_as_recovered(tmp_path, capsys):
    lg = _write(tmp_path, finish=False)
    lg.flush()
    size = lg.path.stat().st_size
    data = lg.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: size - 5])  # the last chunk (eval episode + updates) is damaged
    lg.finish()
    s = _json(capsys, cut)
    assert s["clean_close"] is False and s["end_status"] is None
    assert s["episode_count"] == N_EP and s["bytes_read"] < s["bytes_total"] == size - 5
    assert main(["inspect", str(cut)]) == 0
    assert "NOT closed cleanly" in capsys.readouterr().out


def test_csv_export_flattens_records(logfile, tmp_path, capsys):
    out = tmp_path / "ep.csv"
    assert main(["inspect", str(logfile), "--csv", str(out), "--topic", "/train/episode"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == N_EP
    assert float(rows[3]["team_reward.agent"]) == _team(3)["agent"]
    assert float(rows[5]["perturbation.agent_0.max"]) == pytest.approx(0.1)
    assert int(rows[-1]["frames"]) == 100 * N_EP and "log_time_ns" in rows[0]
    out2 = tmp_path / "up.csv"
    assert main(["inspect", str(logfile), "--csv", str(out2), "--topic", "/train/update"]) == 0
    assert [float(r["losses.loss_actor"]) for r in csv.DictReader(out2.open())] == pytest.approx([0.1 * u for u in range(N_UP)])
    capsys.readouterr()
    assert main(["inspect", str(logfile), "--csv", str(out2), "--topic", "/nope"]) == 2
    assert "/train/episode" in capsys.readouterr().err


def test_plot_is_written(logfile, tmp_path):
    import matplotlib.image as mpimg

    out = tmp_path / "curves.png"
    assert main(["inspect", str(logfile), "--plot", str(out)]) == 0
    img = mpimg.imread(out)
    assert img.shape[0] > 500 and img.shape[1] > 800
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_not_mcap_gives_one_line_error_and_exit_2(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("just some text\n")
    proc = subprocess.run([sys.executable, "-m", "torchrl_mgspa.cli", "inspect", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mgspa: error:") and "not an MCAP file" in lines[0]
    assert main(["inspect", str(tmp_path / "missing.mcap")]) == 2
