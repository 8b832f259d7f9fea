"""Short training runs whose final parameters and rewards two checkouts can compare bit for bit.

For optimisations meant to compute exactly what the code did before: run this with the old
checkout first on ``PYTHONPATH`` and with the new one, then ``--compare`` the two files. Equal
parameters after training mean equal learning curves, without re-running them. The runs: MADDPG,
M3DDPG and RMAAC (also with history-dependent policies, h = 4) on mpe2 CN (the paper's schedule,
shortened), and MADDPG (BenchMARL-equal work) and M3DDPG on VMAS CN (one actor step per round, as
W1/W2).

Examples:
    PYTHONPATH=<old checkout> python tools/perf/bit_identity.py --out before.pt
    python tools/perf/bit_identity.py --out after.pt
    python tools/perf/bit_identity.py --compare before.pt after.pt
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

__all__ = ["RUNS", "main"]

_MPE2 = dict(scenario="cn", episodes=40, warmup_frames=200, batch_size=64, iterations=4, buffer_size=5000,
             frames_per_update=100)
_VMAS = dict(scenario="cn", backend="vmas", num_envs=8, episodes=80, warmup_frames=200, batch_size=64, iterations=1,
             critic_steps=1, buffer_size=5000, frames_per_update=20)
RUNS = {
    "mpe2_maddpg": dict(algo="maddpg", **_MPE2),
    "mpe2_m3ddpg": dict(algo="m3ddpg", **_MPE2),
    "mpe2_rmaac": dict(algo="rmaac", **_MPE2),
    "mpe2_rmaac_history": dict(algo="rmaac", history=4, **_MPE2),
    "vmas_maddpg_equal_work": dict(algo="maddpg", share_params=True, other_actions="policy", **_VMAS),
    "vmas_m3ddpg": dict(algo="m3ddpg", **_VMAS),
}


def _train(runs: list[str], episodes_scale: float) -> dict:
    import torch

    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.trainer import Trainer

    torch.set_num_threads(1)
    out = {}
    with tempfile.TemporaryDirectory(prefix="bit_identity_") as tmp:
        for name in runs:
            kw = dict(RUNS[name])
            kw["episodes"] = max(kw.get("num_envs", 1), int(kw["episodes"] * episodes_scale))
            trainer = Trainer(TrainConfig(**kw), Path(tmp) / name)
            summary = trainer.run()
            out[name] = {"params": {k: v.clone() for k, v in trainer.parts.loss.state_dict().items()},
                         "episode_rewards": list(trainer.recent), "update_rounds": summary["update_rounds"]}
            print(f"bit_identity: {name}: {summary['update_rounds']} update rounds, recent mean reward "
                  f"{summary['recent_mean_reward']}", file=sys.stderr)
    return out


def compare(a: dict, b: dict) -> dict[str, dict]:
    """Per run present in both: whether every parameter and every episode reward is equal."""
    import torch

    out = {}
    for name in sorted(set(a) & set(b)):
        pa, pb = a[name]["params"], b[name]["params"]
        same_keys = set(pa) == set(pb)
        diff = max(((pa[k].double() - pb[k].double()).abs().max().item() for k in pa if k in pb), default=0.0)
        out[name] = {"params_equal": same_keys and all(torch.equal(pa[k], pb[k]) for k in pa),
                     "max_abs_diff": diff,
                     "rewards_equal": a[name]["episode_rewards"] == b[name]["episode_rewards"]}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the runs' final parameters and rewards here")
    parser.add_argument("--compare", type=Path, nargs=2, metavar=("A", "B"))
    parser.add_argument("--runs", nargs="+", choices=tuple(RUNS), default=list(RUNS))
    parser.add_argument("--scale", type=float, default=1.0, help="episodes multiplier (toy runs)")
    args = parser.parse_args(argv)
    if (args.out is None) == (args.compare is None):
        print("bit_identity: error: give exactly one of --out FILE and --compare A B", file=sys.stderr)
        return 2
    import torch

    if args.compare:
        a, b = (torch.load(p, weights_only=False) for p in args.compare)
        result = compare(a, b)
        if not result:
            print("bit_identity: error: the two files have no run in common", file=sys.stderr)
            return 2
        for name, r in result.items():
            print(f"{name:24s} parameters equal: {r['params_equal']}  max |diff| {r['max_abs_diff']:.3g}  "
                  f"episode rewards equal: {r['rewards_equal']}")
        return 0 if all(r["params_equal"] and r["rewards_equal"] for r in result.values()) else 1
    if args.scale <= 0:
        print("bit_identity: error: --scale must be > 0", file=sys.stderr)
        return 2
    torch.save(_train(args.runs, args.scale), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
