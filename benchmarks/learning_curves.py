"""Learning curves of one configuration, to check that an optimisation left learning unchanged.

Issue 6 asks every optimisation to keep the learning curves statistically unchanged, shown as a
before/after curve. This script trains ``--seeds`` runs of one small configuration with
:class:`~torchrl_mgspa.training.Trainer` (whichever ``torchrl_mgspa`` is first on ``sys.path``: put
an older checkout first with ``PYTHONPATH=<checkout>`` for the "before" side) and writes every
run's per-episode team reward, read back from its MCAP log, as JSON. ``--compare A.json B.json``
plots two such files (mean over seeds ± one standard deviation, in blocks of episodes) and prints
the per-seed final rewards and whether the curves are identical.

Configurations (all CN, batch 1024 unless ``--batch-size``):

* ``vmas-maddpg``: VMAS, 60 envs, MADDPG, one critic + one actor step per 100 frames (W1's
  schedule), 60k frames.
* ``mpe2-maddpg`` / ``mpe2-rmaac``: mpe2, 4 envs, the paper's schedule (one round per 100 frames of
  1 critic + 20 actor [+ state-adversary] steps) after a 2560-frame warm-up, 400 episodes.

Examples:
    PYTHONPATH=/tmp/before python benchmarks/learning_curves.py --config vmas-maddpg --out before.json
    python benchmarks/learning_curves.py --config vmas-maddpg --out after.json
    python benchmarks/learning_curves.py --compare before.json after.json --plot curves.png
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["CONFIGS", "run_curves", "compare", "main"]

CONFIGS: dict[str, dict[str, Any]] = {
    "vmas-maddpg": dict(algo="maddpg", backend="vmas", num_envs=60, episodes=2400, iterations=1, critic_steps=1,
                        frames_per_update=100, warmup_frames=0),
    "mpe2-maddpg": dict(algo="maddpg", backend="mpe2", num_envs=4, episodes=400, warmup_frames=2560),
    "mpe2-rmaac": dict(algo="rmaac", backend="mpe2", num_envs=4, episodes=400, warmup_frames=2560),
    "mpe2-m3ddpg": dict(algo="m3ddpg", backend="mpe2", num_envs=4, episodes=400, warmup_frames=2560),
}


def _git_rev(module_file: str) -> str | None:
    try:
        return subprocess.run(["git", "-C", str(Path(module_file).parent), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10).stdout.strip() or None
    except OSError:
        return None


def run_curves(config: str, seeds: list[int], *, batch_size: int = 1024, threads: int = 1,
               episodes: int | None = None) -> dict[str, Any]:
    """Trains one run per seed and returns ``{"runs": [{"seed", "rewards", "wall_s"}], ...}``
    (``episodes`` overrides the configuration's length, for toy runs)."""
    import torch

    import torchrl_mgspa
    from torchrl_mgspa.loggers import read_mcap
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.trainer import Trainer

    if config not in CONFIGS:
        raise ValueError(f"config must be one of {', '.join(CONFIGS)}; got {config!r}")
    torch.set_num_threads(threads)
    settings = dict(CONFIGS[config])
    if episodes is not None:
        settings["episodes"] = episodes
    runs = []
    for seed in seeds:
        cfg = TrainConfig(scenario="cn", seed=seed, batch_size=batch_size, checkpoint_every=0, save_buffer=False,
                          **settings)
        with tempfile.TemporaryDirectory(prefix="curves_") as tmp:
            t0 = time.perf_counter()
            Trainer(cfg, Path(tmp) / "run").run()
            wall = time.perf_counter() - t0
            log = read_mcap(Path(tmp) / "run")
        episodes = [rec for _, rec in log.messages.get("/train/episode", [])]
        rewards = [sum(r["team_reward"].values()) / len(r["team_reward"]) for r in episodes]
        runs.append({"seed": seed, "rewards": rewards, "wall_s": wall})
        print(f"{config} seed {seed}: {len(rewards)} episodes in {wall:.1f} s, last-100 mean "
              f"{statistics.fmean(rewards[-100:]):.3f}", file=sys.stderr, flush=True)
    return {"config": config, "settings": settings, "batch_size": batch_size, "seeds": seeds,
            "package_file": torchrl_mgspa.__file__, "git_rev": _git_rev(torchrl_mgspa.__file__), "runs": runs}


def _blocks(rewards: list[float], size: int) -> list[float]:
    return [statistics.fmean(rewards[i:i + size]) for i in range(0, len(rewards) - size + 1, size)]


def compare(a: dict[str, Any], b: dict[str, Any], *, block: int = 100, plot: Path | None = None) -> dict[str, Any]:
    """Per-seed final means (last ``block`` episodes), whether the curves are identical, and a plot."""
    by_seed = {r["seed"]: r for r in b["runs"]}
    rows = []
    for r in a["runs"]:
        other = by_seed.get(r["seed"])
        if other is None:
            continue
        n = min(len(r["rewards"]), len(other["rewards"]))
        diff = max((abs(x - y) for x, y in zip(r["rewards"][:n], other["rewards"][:n])), default=0.0)
        rows.append({"seed": r["seed"], "final_a": statistics.fmean(r["rewards"][-block:]),
                     "final_b": statistics.fmean(other["rewards"][-block:]), "max_abs_episode_diff": diff,
                     "identical": diff == 0.0 and len(r["rewards"]) == len(other["rewards"]),
                     "wall_a_s": r["wall_s"], "wall_b_s": other["wall_s"]})
    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        for data, label, style in ((a, f"before ({a.get('git_rev')})", "-"), (b, f"after ({b.get('git_rev')})", "--")):
            curves = [_blocks(r["rewards"], block) for r in data["runs"]]
            m = min(len(c) for c in curves)
            mean = [statistics.fmean(c[i] for c in curves) for i in range(m)]
            sd = [statistics.pstdev([c[i] for c in curves]) for i in range(m)]
            x = [(i + 1) * block for i in range(m)]
            ax.plot(x, mean, style, label=label)
            ax.fill_between(x, [u - s for u, s in zip(mean, sd)], [u + s for u, s in zip(mean, sd)], alpha=0.2)
        ax.set_xlabel("episode")
        ax.set_ylabel(f"team reward (mean of {block} episodes)")
        ax.set_title(f"{a['config']}, seeds {a['seeds']}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(plot, dpi=120)
    return {"config": a["config"], "rows": rows, "all_identical": all(r["identical"] for r in rows)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=tuple(CONFIGS), default="vmas-maddpg")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--episodes", type=int, default=None, help="override the configuration's length (toy runs)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--compare", type=Path, nargs=2, metavar=("BEFORE", "AFTER"))
    parser.add_argument("--block", type=int, default=100, help="episodes per point of the plotted curve")
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.compare:
        a, b = (json.loads(p.read_text()) for p in args.compare)
        result = compare(a, b, block=args.block, plot=args.plot)
    else:
        try:
            result = run_curves(args.config, args.seeds, batch_size=args.batch_size, episodes=args.episodes)
        except ValueError as err:
            print(f"learning_curves: error: {err}", file=sys.stderr)
            return 2
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(json.dumps(result["rows"], indent=1) if args.compare else f"wrote {args.out}" if args.out else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
