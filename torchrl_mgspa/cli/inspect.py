"""`mgspa inspect FILE.mcap|RUN_DIR`: summary, JSON, CSV export and learning-curve plot of an MCAP log."""

from __future__ import annotations

import argparse
import json
from typing import Any

__all__ = ["register", "summarize", "flatten", "figure", "smoothing_window"]


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="summarise, export or plot an MCAP run log (clean or truncated)",
        description="Read an MCAP log written by MCAPLogger (a file, a run directory of log*.mcap segments, "
        "or several files) and print a summary; a truncated file is read up to its last complete chunk.",
    )
    p.add_argument("paths", nargs="+", metavar="FILE.mcap|RUN_DIR", help="an MCAP file, a run directory, or several segment files")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--csv", metavar="OUT", help="export one channel (--topic) as a CSV table, nested fields flattened")
    p.add_argument("--topic", default="/train/episode", help="channel for --csv (default: /train/episode)")
    p.add_argument("--plot", metavar="OUT.png", help="learning curves: team reward against frames, perturbation size below")
    p.add_argument("--compare", action="store_true",
                   help="several paths are different runs: summarise each (without it they must be one run's segments)")
    p.set_defaults(func=_run)


def flatten(record: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> one level with dotted keys; lists become JSON strings."""
    out: dict[str, Any] = {}
    if isinstance(record, dict):
        for k, v in record.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict):
                out.update(flatten(v, key))
            elif isinstance(v, list):
                out[key] = json.dumps(v)
            else:
                out[key] = v
    else:
        out[prefix or "value"] = record
    return out


def _reward_stats(records: list[dict]) -> dict[str, Any]:
    """Per-team statistics, the same function as ``mgspa train``'s summary (loggers/stats.py)."""
    from torchrl_mgspa.loggers.stats import team_reward_stats

    if not records:
        return {"count": 0, "final_team_reward": None, "best_team_reward": None, "final_frames": None,
                "last_k": 0, "last_mean_team_reward": None}
    st = team_reward_stats(r.get("team_reward", {}) for r in records)
    return {"count": len(records), "final_team_reward": records[-1].get("team_reward", {}),
            "best_team_reward": st["best"], "final_frames": records[-1].get("frames"),
            "last_k": st["last_k"], "last_mean_team_reward": st["last_mean"]}


def summarize(run) -> dict[str, Any]:
    """The machine-readable summary printed by ``--json``."""
    from dataclasses import asdict

    train = _reward_stats(run.records("/train/episode"))
    ev = _reward_stats(run.records("/eval/episode"))
    return {
        "paths": [s.path for s in run.segments],
        "clean_close": run.clean_close,
        "end_status": run.end_status,
        "bytes_total": run.bytes_total,
        "bytes_read": run.bytes_read,
        "message_count": run.message_count,
        "duration_s": run.duration_s,
        "channels": run.channels,
        "episode_count": train["count"],
        "eval_episode_count": ev["count"],
        "update_count": len(run.records("/train/update")),
        "final_frames": train["final_frames"],
        "final_team_reward": train["final_team_reward"],
        "best_team_reward": train["best_team_reward"],
        "last_k": train["last_k"],
        "last_mean_team_reward": train["last_mean_team_reward"],
        "eval_final_team_reward": ev["final_team_reward"],
        "eval_best_team_reward": ev["best_team_reward"],
        "eval_last_k": ev["last_k"],
        "eval_last_mean_team_reward": ev["last_mean_team_reward"],
        "rmaq_episode_count": len(run.records("/rmaq/episode")),
        "config": run.config,
        "versions": run.versions,
        "segments": [asdict(s) for s in run.segments],
    }


def _fmt_rewards(d: dict | None) -> str:
    if not d:
        return "-"
    return ", ".join(f"{g}={v:.3f}" if isinstance(v, (int, float)) else f"{g}={v}" for g, v in d.items())


def _print_text(s: dict[str, Any]) -> None:
    print(f"log: {', '.join(s['paths'])}")
    if s["clean_close"]:
        print(f"state: closed cleanly ({s['end_status'] or 'no run_end record'}), {s['message_count']} messages, {s['bytes_total']} bytes")
    else:
        pct = 100.0 * s["bytes_read"] / s["bytes_total"] if s["bytes_total"] else 0.0
        print(f"state: NOT closed cleanly; recovered {s['message_count']} messages, read {s['bytes_read']} of "
              f"{s['bytes_total']} bytes ({pct:.1f}%)")
        for seg in s["segments"]:
            if seg["error"]:
                print(f"  {seg['path']}: {seg['error']}")
    print(f"duration: {s['duration_s']:.1f} s")
    print("channels:")
    width = max((len(t) for t in s["channels"]), default=0)
    for t, n in s["channels"].items():
        print(f"  {t:<{width}}  {n}")
    if s["episode_count"] or not s.get("rmaq_episode_count"):
        print(f"train episodes: {s['episode_count']} (frames {s['final_frames']}), updates: {s['update_count']}")
    if s["episode_count"]:
        print(f"  team reward, mean of the last {s['last_k']} episodes: {_fmt_rewards(s['last_mean_team_reward'])}")
        print(f"  team reward, final episode:  {_fmt_rewards(s['final_team_reward'])}")
        print(f"  team reward, best episode:   {_fmt_rewards(s['best_team_reward'])}")
    if s.get("rmaq_episode_count"):
        print(f"RMAQ episodes (/rmaq/episode): {s['rmaq_episode_count']}")
    if s["eval_episode_count"]:
        print(f"eval episodes: {s['eval_episode_count']}; team reward, mean of the last {s['eval_last_k']} episodes: "
              f"{_fmt_rewards(s['eval_last_mean_team_reward'])}; best episode: {_fmt_rewards(s['eval_best_team_reward'])}")
    print(f"config: {json.dumps(s['config'], sort_keys=True) if s['config'] is not None else '-'}")
    if s["versions"]:
        print("versions: " + ", ".join(f"{k} {v}" for k, v in s["versions"].items()))


def _write_csv(run, topic: str, out: str) -> int:
    import csv

    records = run.messages.get(topic)
    if not records:
        raise ValueError(f"--topic {topic!r} has no messages; topics in this log: {sorted(run.channels)}")
    rows, columns = [], ["log_time_ns"]
    seen = set(columns)
    for t, rec in records:
        row = {"log_time_ns": t, **flatten(rec)}
        for k in row:
            if k not in seen:
                seen.add(k)
                columns.append(k)
        rows.append(row)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        w.writerows(rows)
    return len(rows)


def smoothing_window(n_episodes: int) -> int:
    """Episodes per running mean in ``--plot``: a tenth of the run, at most 100 (1: no smoothing)."""
    return max(1, min(100, n_episodes // 10))


def _running_mean(y: list[float], win: int) -> list[float]:
    out, acc, q = [], 0.0, []
    for v in y:
        q.append(v)
        acc += v
        if len(q) > win:
            acc -= q.pop(0)
        out.append(acc / len(q))
    return out


def _per_batch(x: list, y: list[float]) -> tuple[list, list[float]]:
    """One point per distinct frame count (a vectorised run's batch of episodes ends at one frame
    count): the mean of the batch's values."""
    xs: list = []
    groups: list[list[float]] = []
    for a, b in zip(x, y):
        if xs and xs[-1] == a:
            groups[-1].append(b)
        else:
            xs.append(a)
            groups.append([b])
    return xs, [sum(g) / len(g) for g in groups]


def _perturbation_points(src: list[dict]) -> dict[str, list[tuple[int, float, float]]]:
    by_team: dict[str, list[tuple[int, float, float]]] = {}
    for r in src:
        pert = r.get("perturbation")
        if not pert:
            continue
        groups: dict[str, list[dict]] = {}
        for agent, v in pert.items():
            team = agent.rsplit("_", 1)[0] if agent.rsplit("_", 1)[0] in r.get("team_reward", {}) else "all agents"
            groups.setdefault(team, []).append(v)
        for team, vs in groups.items():
            means = [v["mean"] for v in vs if v.get("mean") is not None]
            maxes = [v["max"] for v in vs if v.get("max") is not None]
            if means:
                by_team.setdefault(team, []).append((r["frames"], sum(means) / len(means), max(maxes)))
    return by_team


def _plot(run, out: str) -> None:
    import matplotlib.pyplot as plt

    fig = figure(run)
    try:
        fig.savefig(out, dpi=110)
    finally:
        plt.close(fig)


def figure(run):
    """The ``--plot`` figure of a read log (a matplotlib Figure; the caller saves and closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train, ev = run.records("/train/episode"), run.records("/eval/episode")
    if not train and not ev:
        rmaq = run.records("/rmaq/episode")
        if rmaq:
            return _rmaq_figure(rmaq)
        raise ValueError(f"nothing to plot: the log has no /train/episode, /eval/episode or /rmaq/episode messages "
                         f"(topics: {sorted(run.channels)})")
    pert = {"train": _perturbation_points(train), "eval": _perturbation_points(ev)}
    # A run without state adversaries (clean MADDPG, M3DDPG) records ‖s̃ − s‖ = 0: no panel for it.
    has_pert = any(m > 0 or mx > 0 for d in pert.values() for pts in d.values() for _, m, mx in pts)
    if has_pert:
        fig, (ax_r, ax_p) = plt.subplots(2, 1, figsize=(9, 7), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    else:
        fig, ax_r = plt.subplots(1, 1, figsize=(9, 5))
        ax_p = None
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    teams = list(dict.fromkeys(g for r in train + ev for g in r.get("team_reward", {})))
    for i, g in enumerate(teams):
        c = colors[i % len(colors)]
        pts = [(r["frames"], r["team_reward"][g]) for r in train if r.get("team_reward", {}).get(g) is not None]
        if pts:
            x, y = zip(*pts)
            win = smoothing_window(len(y))
            xb, yb = _per_batch(list(x), list(y))
            per_batch = len(y) / len(xb)
            raw_label = f"{g} (train{', mean of each batch of %g episodes' % per_batch if per_batch > 1 else ''})"
            if win > 1:
                # running mean over episodes, drawn once per batch (its last episode's value)
                ends = {}
                for a, v in zip(x, _running_mean(list(y), win)):
                    ends[a] = v
                ax_r.plot(xb, yb, color=c, alpha=0.25, linewidth=0.8)
                ax_r.plot(xb, [ends[a] for a in xb], color=c, linewidth=2,
                          label=f"{g} (train, running mean of {win} episodes)")
            else:
                ax_r.plot(xb, yb, color=c, linewidth=1.5, label=raw_label + ", not smoothed")
        pts = [(r["frames"], r["team_reward"][g]) for r in ev if r.get("team_reward", {}).get(g) is not None]
        if pts:
            x, y = zip(*pts)
            ax_r.plot(x, y, "o--", color=c, markersize=4, label=f"{g} (eval)")
    ax_r.set_ylabel("episode reward (mean over team's agents)")
    ax_r.legend(loc="best", fontsize=8)
    ax_r.grid(alpha=0.3)
    if ax_p is not None:
        for kind, style in (("train", "-"), ("eval", "o--")):
            for team, pts in pert[kind].items():
                c = colors[(teams.index(team) if team in teams else len(teams)) % len(colors)]
                x, m, mx = zip(*pts)
                xb, mb = _per_batch(list(x), list(m))
                ax_p.plot(xb, mb, style, color=c, markersize=4, label=f"{team} mean ({kind})")
                if kind == "train":  # eval max would only add clutter: eval markers show the mean
                    xb, mxb = _per_batch(list(x), list(mx))
                    ax_p.plot(xb, mxb, ":", color=c, alpha=0.7, label=f"{team} max ({kind})")
        norm = next((r.get("perturbation_norm") for r in train + ev if r.get("perturbation_norm")), "l2")
        ax_p.set_ylabel(f"‖s̃ − s‖ ({norm})")
        ax_p.set_title("perturbation applied by the state adversaries (solid: mean over steps and team agents; "
                       "dotted: max)", fontsize=9)
        ax_p.set_xlabel("env frames")
        ax_p.grid(alpha=0.3)
        ax_p.legend(loc="best", fontsize=8, ncol=2)
    else:
        ax_r.set_xlabel("env frames")
    cfg = run.config or {}
    exp = next((m.get("exp_name") for m in run.metadata.get("run", [])), None)
    title = " / ".join(str(x) for x in (exp, cfg.get("algorithm") or cfg.get("algo"), cfg.get("scenario") or cfg.get("env")) if x)
    status = "" if run.clean_close else " (recovered from a truncated log)"
    what = "reward per team and perturbation size" if has_pert else "reward per team (no state perturbation)"
    fig.suptitle(f"{title or 'run'}: {what}{status}")
    fig.tight_layout()
    return fig


def _rmaq_figure(records: list[dict]):
    """RMAQ logs (``mgspa rmaq``): every numeric field of /rmaq/episode against the episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fields = [k for k, v in flatten(records[-1]).items()
              if k != "episode" and isinstance(v, (int, float)) and not isinstance(v, bool)]
    if not fields:
        raise ValueError("nothing to plot: the /rmaq/episode messages have no numeric field")
    fig, axes = plt.subplots(len(fields), 1, figsize=(9, 2.2 * len(fields) + 1), sharex=True, squeeze=False)
    for ax, k in zip(axes[:, 0], fields):
        pts = [(r.get("episode"), flatten(r).get(k)) for r in records]
        pts = [(a, b) for a, b in pts if isinstance(b, (int, float)) and a is not None]
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, linewidth=1.2)
        ax.set_ylabel(k, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("RMAQ episode")
    fig.suptitle("RMAQ run: /rmaq/episode")
    fig.tight_layout()
    return fig


def _check_output(flag: str, out: str) -> None:
    """One line (exit 2) for an output path that cannot be written, before the log is read (the CSV
    and the figure are written into an existing directory)."""
    from torchrl_mgspa.cli.paths import check_file

    check_file(flag, out, parents=False)


def _one_run(paths: list[str], compare: bool) -> None:
    """Refuses a log given twice, and logs of different runs unless ``compare`` (one line each)."""
    from pathlib import Path

    from torchrl_mgspa.loggers.reader import find_segments, read_mcap

    seen: dict[Path, str] = {}
    for x in paths:
        p = Path(x)
        for f in (find_segments(p) if p.is_dir() else [p] if p.exists() else []):
            r = f.resolve()
            if r in seen:
                raise ValueError(f"{f} is given twice ({seen[r]} and {x}); each log is read once")
            seen[r] = x
    if len(paths) < 2 or compare:
        return
    first = None
    for x in paths:
        cfg, where = read_mcap(x).config, Path(x) if Path(x).is_dir() else Path(x).parent
        if first is None:
            first = (x, cfg, where.resolve())
            continue
        if cfg != first[1] or where.resolve() != first[2]:
            diff = sorted(k for k in set(cfg or {}) | set(first[1] or {}) if (cfg or {}).get(k) != (first[1] or {}).get(k))
            why = f"their configs differ in {', '.join(diff[:4])}" if diff else "they are in different run directories"
            raise ValueError(f"{first[0]} and {x} are logs of different runs ({why}); give --compare to summarise each")


def _run(args: argparse.Namespace) -> int:
    from torchrl_mgspa.cli import CLIError
    from torchrl_mgspa.loggers.reader import read_mcap

    for flag, out in (("--csv", args.csv), ("--plot", args.plot)):
        if out:
            _check_output(flag, out)
    _one_run(args.paths, getattr(args, "compare", False))
    if getattr(args, "compare", False) and len(args.paths) > 1:
        if args.csv or args.plot:
            raise ValueError("--compare summarises each run; --csv and --plot take one run")
        summaries = [summarize(read_mcap(x)) for x in args.paths]
        if args.json:
            print(json.dumps(summaries, indent=2, default=str))
        else:
            for x, s in zip(args.paths, summaries):
                print(f"== {x}")
                _print_text(s)
        return 0
    run = read_mcap(args.paths[0] if len(args.paths) == 1 else args.paths)
    s = summarize(run)
    if args.csv:
        try:
            n = _write_csv(run, args.topic, args.csv)
        except OSError as err:
            raise CLIError(f"cannot write --csv {args.csv}: {err.strerror or err}") from None
        if not args.json:
            print(f"wrote {n} rows of {args.topic} to {args.csv}")
    if args.plot:
        try:
            _plot(run, args.plot)
        except OSError as err:
            raise CLIError(f"cannot write --plot {args.plot}: {err.strerror or err}") from None
        if not args.json:
            print(f"wrote plot to {args.plot}")
    if args.json:
        print(json.dumps(s, indent=2, default=str))
    elif not (args.csv or args.plot):
        _print_text(s)
    return 0
