"""``mgspa bench``: train and test the paper's grid (RMAAC f1/f2, MADDPG, M3DDPG × scenarios × seeds)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys

__all__ = ["register"]

# Listed here (checked against torchrl_mgspa.bench by a test) so that `mgspa --help` does not import torch.
PROFILES = ("quick", "paper", "core")
ALGOS = ("rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg", "rmaac-linear-qsa", "maddpg-noise")


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(
        name, help="run the paper's benchmark grid (resumable; local pool or Ray)",
        description="Train every method on every scenario and seed, test each run under the paper's conditions "
                    "and the worst-case attacks, and write results.jsonl/csv, report.md and figures to --out. "
                    "Finished jobs are not redone; failed jobs are reported and do not stop the others. "
                    "Exit code 0 when every job succeeded, 1 when some failed or were skipped.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--profile", choices=PROFILES, default="quick", help="the grid: scenarios, methods, seeds, budgets")
    p.add_argument("--scenarios", default=None, help="comma-separated (default: the profile's)")
    p.add_argument("--algos", default=None, help=f"comma-separated of {', '.join(ALGOS)} (default: all, with the profile's "
                   "ablations; a list runs only the ablations it names)")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default: the profile's)")
    p.add_argument("--conditions", default=None, help="comma-separated test conditions (default: the profile's)")
    p.add_argument("--train-episodes", type=int, default=None, help="override the profile's training episodes")
    p.add_argument("--train-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any TrainConfig field of every training run (VALUE parsed as JSON), repeatable")
    p.add_argument("--eval-episodes", type=int, default=None, help="override the profile's test episodes")
    p.add_argument("--br-episodes", type=int, default=None,
                   help="override the best-response attack's training budget (episodes)")
    p.add_argument("--history", type=int, default=None, help="h of the history ablation; 0 disables it")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="where the jobs run: a local process pool or Ray")
    p.add_argument("--workers", type=int, default=1,
                   help="local processes (one torch thread each); 1 = in this process")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: a local Ray instance)")
    p.add_argument("--dry-run", action="store_true", help="list the jobs and exit")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: rewrite results.jsonl/csv from the store's job records and (core profile) "
                        "the report given by --results-md")
    p.add_argument("--replay-clean", action="store_true",
                   help="run nothing new: test every finished clean row of the selected grid again from the store's "
                        "weights alone and compare it with the committed row (agrees: within one standard error "
                        "of its test episodes); exit code 1 when a row differs")
    p.add_argument("--results-md", default=None, metavar="FILE.md",
                   help="with --report-only and --profile core: where the report goes (figures beside it, "
                        "in figures/); e.g. docs/results.md")
    p.add_argument("--out", required=True, help="benchmark directory")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if not args.dry_run:  # before the heavy imports; a dry run only lists the jobs
        from torchrl_mgspa.cli.paths import check_dir, check_file

        check_dir("--out", args.out)
        if args.results_md:
            check_file("--results-md", args.results_md)
    from torchrl_mgspa.bench import CONDITIONS, PROFILES as P, build_grid, run_bench
    from torchrl_mgspa.bench.grid import ALGO_VARIANTS, parse_list

    if sum((args.dry_run, args.report_only, args.replay_clean)) > 1:
        raise ValueError("--dry-run, --report-only and --replay-clean exclude each other; give one")
    if args.workers < 1:
        raise ValueError(f"--workers must be an integer >= 1; got {args.workers}")
    kw = {}
    if args.scenarios is not None:
        kw["scenarios"] = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    if args.algos is not None:
        kw["algos"] = parse_list(args.algos, ALGO_VARIANTS, "--algos")
    if args.conditions is not None:
        kw["conditions"] = parse_list(args.conditions, CONDITIONS, "--conditions")
    if args.seeds is not None:
        kw["seeds"] = args.seeds
    overrides = {}
    for item in args.train_set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--train-set must be KEY=VALUE; got {item!r}")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    if overrides:
        from torchrl_mgspa.training import TrainConfig

        TrainConfig.from_dict({**P[args.profile].train, **overrides})  # unknown keys / bad values: one clear error now
    if args.train_episodes is not None:
        overrides["episodes"] = args.train_episodes
    if overrides:
        kw["train_overrides"] = overrides
    if args.eval_episodes is not None:
        kw["eval_episodes"] = args.eval_episodes
    if args.br_episodes is not None:
        kw["best_response"] = {"max_episodes": args.br_episodes}
    if args.history is not None:
        kw["history"] = args.history
    jobs = build_grid(P[args.profile], args.out, **kw)
    if args.replay_clean:
        from torchrl_mgspa.bench.replay import replay_clean_rows

        rows = replay_clean_rows(args.out, job_ids=[j.id for j in jobs], log=None if args.json else print)
        differ = [r for r in rows if not r["agrees"]]
        if args.json:
            print(json.dumps({"rows": len(rows), "differ": len(differ), "replayed": rows}))
        else:
            print(f"{len(rows) - len(differ)} of {len(rows)} clean rows replayed within one standard error")
        return 1 if differ else 0
    if args.report_only:
        from pathlib import Path

        from torchrl_mgspa.bench import results

        out = Path(args.out)
        if not (out / "jobs").is_dir():
            raise ValueError(f"--out {out} holds no benchmark store (no jobs/ directory)")
        rows, failures = results.collect_rows(out)
        paths = results.write_rows(out, rows, failures)
        print(f"{len(rows)} rows: {paths['jsonl']}, {paths['csv']}")
        if args.results_md:
            if args.profile != "core":
                raise ValueError("--results-md writes the core profile's report; use it with --profile core")
            from torchrl_mgspa.bench.core_report import write_core_report

            md = Path(args.results_md)
            command = "mgspa " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["bench"] else \
                f"mgspa bench --profile core --out {args.out} --report-only --results-md {args.results_md}"
            write_core_report(out, md, fig_dir=md.parent / "figures", command=command, grid_jobs=jobs)
            print(f"report: {md}")
        return 0
    if args.dry_run:
        for j in jobs:
            print(j.id)
        print(f"{len(jobs)} jobs ({sum(j.kind == 'train' for j in jobs)} training)")
        return 0
    command = "mgspa " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["bench"] else None
    res = run_bench(args.out, profile=args.profile, backend=args.backend, workers=args.workers,
                    ray_address=args.ray_address, jobs=jobs, command=command,
                    log=None if args.json else print)
    status = {}
    for rec in res["records"].values():
        status[rec["status"]] = status.get(rec["status"], 0) + 1
    summary = {"out": args.out, "jobs": len(jobs), "status": status, "rows": len(res["rows"]),
               "failures": res["failures"], "wall_s": round(res["wall_s"], 1),
               **{k: str(v) for k, v in res["paths"].items()}}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{len(jobs)} jobs: {status}; {len(res['rows'])} rows in {res['wall_s']:.0f} s")
        print(f"rows:   {res['paths']['jsonl']}, {res['paths']['csv']}")
        print(f"report: {res['paths']['report']}")
    return 1 if res["failures"] else 0
