"""``mgspa bench``: the paper's RMAAC experiments (and the worst-case attacks) as a resumable grid.

- :mod:`~torchrl_mgspa.bench.grid`: profiles (``quick``, ``paper``), methods, test conditions, jobs.
- :mod:`~torchrl_mgspa.bench.runner`: runs jobs on a local process pool or on Ray, resumable.
- :mod:`~torchrl_mgspa.bench.results`: rows (JSONL/CSV), aggregates over seeds, Markdown and figures.
"""

from torchrl_mgspa.bench.grid import ALGO_VARIANTS, CONDITIONS, PROFILES, Job, build_grid
from torchrl_mgspa.bench.runner import run_jobs

__all__ = ["ALGO_VARIANTS", "CONDITIONS", "PROFILES", "Job", "build_grid", "run_bench", "run_jobs"]


def run_bench(out_dir, *, profile="quick", backend="local", workers=1, ray_address=None, log=print,
              jobs=None, command=None, fig_prefix="results_", **grid_kwargs):
    """Builds the grid of ``profile`` (or runs ``jobs``), runs it, writes rows, report and figures.

    Returns ``{"records", "rows", "failures", "report", "figures", "paths", "wall_s"}``.
    """
    import time
    from pathlib import Path

    from torchrl_mgspa.bench import results

    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {', '.join(PROFILES)}; got {profile!r}")
    t0 = time.monotonic()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if jobs is None:
        jobs = build_grid(PROFILES[profile], out, **grid_kwargs)
    records = run_jobs(jobs, out, backend=backend, workers=workers, ray_address=ray_address, log=log)
    rows, failures = results.collect_rows(out)
    paths = results.write_rows(out, rows, failures)
    figures = results.write_figures(rows, out / "figures", prefix=fig_prefix) if rows else {}
    wall = time.monotonic() - t0
    rel = {k: str(Path(v).relative_to(out)) for k, v in figures.items()}
    report = results.report_markdown(out, rows, failures, figures=rel, command=command, wall_s=wall)
    (out / "report.md").write_text(report)
    paths["report"] = out / "report.md"
    return {"records": records, "rows": rows, "failures": failures, "report": report, "figures": figures,
            "paths": paths, "wall_s": wall}
