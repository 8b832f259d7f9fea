"""Reproduce the paper's RMAAC experiments: `mgspa bench` plus copying the figures into docs/.

    python benchmarks/paper_rmaac.py --profile quick --out runs/bench-quick --docs docs
    python benchmarks/paper_rmaac.py --profile paper --out runs/bench-paper --workers 16 --docs docs
    python benchmarks/paper_rmaac.py --profile paper --backend ray --ray-address auto --out /shared/bench

Everything except --docs is passed to `mgspa bench` (see `mgspa bench --help`). With --docs DIR the
figures are copied to DIR/figures/results_*.png and the generated report to DIR/results_generated.md
(docs/results.md itself is written by hand from it: it says what the numbers mean).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--docs", default=None)
    pre.add_argument("--out", required=True)
    known, _ = pre.parse_known_args(argv)
    rest = [a for i, a in enumerate(argv) if a != "--docs" and (i == 0 or argv[i - 1] != "--docs")]
    from torchrl_mgspa.cli import main as mgspa

    rc = mgspa(["bench", *rest])
    if known.docs:
        out, docs = Path(known.out), Path(known.docs)
        (docs / "figures").mkdir(parents=True, exist_ok=True)
        for fig in sorted((out / "figures").glob("results_*.png")):
            shutil.copy(fig, docs / "figures" / fig.name)
        if (out / "report.md").is_file():
            text = (out / "report.md").read_text().replace("](figures/", "](figures/")
            (docs / "results_generated.md").write_text(text)
    return rc


if __name__ == "__main__":
    sys.exit(main())
