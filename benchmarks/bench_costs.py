"""Per-episode cost of the `paper` profile's settings on this machine, to estimate the full grid.

    python benchmarks/bench_costs.py --scenario cn --episodes 40 --out /tmp/costs

For each algorithm: run A trains `warm` episodes without any update (collection + set-up only); run B
trains `warm + episodes` episodes with the paper's Table tab_para settings (batch 1024, 20 iteration
steps, one update round per 100 frames) after a warm-up of `warm` episodes. (T_B - T_A) / episodes is
the cost of one training episode in the update phase, where the paper's 10k-episode runs spend
nearly all their time. Test cost: seconds per test episode of the clean, trained, critic and MAD
conditions on run B. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="cn")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--warm", type=int, default=41, help="warm-up episodes (the paper's code: 1024x25 frames)")
    ap.add_argument("--test-episodes", type=int, default=10)
    ap.add_argument("--algos", default="rmaac,maddpg,m3ddpg")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from torchrl_mgspa.evaluation import evaluate
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.trainer import Trainer

    out = Path(args.out)
    res: dict = {"scenario": args.scenario, "torch_threads": 1, "episodes_timed": args.episodes}
    for algo in args.algos.split(","):
        base = TrainConfig(algo=algo, scenario=args.scenario, buffer_size=200_000, save_buffer=False,
                           checkpoint_every=0, warmup_frames=args.warm * 25)
        t0 = time.monotonic()
        Trainer(base.replace(episodes=args.warm, warmup_frames=10**9), out / f"{algo}-A").run()
        t_a = time.monotonic() - t0
        t0 = time.monotonic()
        Trainer(base.replace(episodes=args.warm + args.episodes), out / f"{algo}-B").run()
        t_b = time.monotonic() - t0
        res[f"{algo}_s_per_training_episode"] = round((t_b - t_a) / args.episodes, 3)
        res[f"{algo}_s_per_collect_only_episode"] = round(t_a / args.warm, 3)
    for attack in ("none", "trained", "critic", "mad"):
        t0 = time.monotonic()
        evaluate(out / "rmaac-B", attack=attack, episodes=args.test_episodes, seed=1)
        res[f"test_s_per_episode_{attack}"] = round((time.monotonic() - t0) / args.test_episodes, 3)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
