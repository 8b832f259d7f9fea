"""One MADDPG update round of W1/W2's equal-work configuration written as plain PyTorch: a reference.

What the arithmetic of one round costs on this machine without tensordict, torchrl, checks or
logging: shared 2×64 actor and centralised critic over 3 agents (CN: 18-d observations, 5-d
actions), batch 1024, one critic step (TD(0) target from target networks), one actor step with every
agent's current action in the critic (BenchMARL's update), fused Adam, soft target update. It is not
a second implementation of the package (no replay buffer, no exploration, random data); it only
gives a floor to compare our round with (``step_costs.py``'s ``round`` at the same sizes: VMAS CN
has 14-d observations and 2-d actions).

Examples:
    python tools/perf/plain_round.py
    python tools/perf/plain_round.py --obs 14 --act 2
    python tools/perf/step_costs.py --workload W1 --share-params --other-actions policy
    python tools/perf/plain_round.py --batch-size 8 --repeats 200
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from step_costs import _median_ms  # noqa: E402  (the tools' one timing helper)

__all__ = ["plain_round_ms", "main"]


def make_plain_round(*, batch_size: int = 1024, n: int = 3, obs: int = 18, act: int = 5):
    """One round as a callable (fixed random data; every call updates the networks)."""
    import torch
    from torch import nn

    def mlp(i: int, o: int) -> nn.Module:
        return nn.Sequential(nn.Linear(i, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, o))

    b = batch_size
    actor, critic = mlp(obs, act), mlp(n * (obs + act), 1)
    t_actor, t_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    opt_a = torch.optim.Adam(actor.parameters(), lr=0.01, fused=True)
    opt_c = torch.optim.Adam(critic.parameters(), lr=0.01, fused=True)
    o, a, o2, r = torch.randn(b, n, obs), torch.rand(b, n, act), torch.randn(b, n, obs), torch.randn(b, 1)
    sources = list(actor.parameters()) + list(critic.parameters())
    targets = list(t_actor.parameters()) + list(t_critic.parameters())

    def round_() -> None:
        with torch.no_grad():
            y = r + 0.95 * t_critic(torch.cat([o2.reshape(b, -1), torch.tanh(t_actor(o2)).reshape(b, -1)], -1))
        value = (critic(torch.cat([o.reshape(b, -1), a.reshape(b, -1)], -1)) - y).pow(2).mean()
        opt_c.zero_grad()
        value.backward()
        opt_c.step()
        for p in critic.parameters():
            p.requires_grad_(False)
        loss = -critic(torch.cat([o.reshape(b, -1), torch.tanh(actor(o)).reshape(b, -1)], -1)).mean()
        opt_a.zero_grad()
        loss.backward()
        opt_a.step()
        for p in critic.parameters():
            p.requires_grad_(True)
        with torch.no_grad():
            torch._foreach_lerp_(targets, sources, 0.01)

    return round_


def plain_round_ms(*, batch_size: int = 1024, repeats: int = 100, n: int = 3, obs: int = 18, act: int = 5) -> float:
    """Median wall time of one round in ms (one torch thread)."""
    import torch

    torch.set_num_threads(1)
    return _median_ms(make_plain_round(batch_size=batch_size, n=n, obs=obs, act=act), repeats=repeats, warmup=10)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--obs", type=int, default=18, help="observation size per agent (mpe2 CN 18, VMAS CN 14)")
    parser.add_argument("--act", type=int, default=5, help="action size per agent (mpe2 CN 5, VMAS CN 2)")
    args = parser.parse_args(argv)
    if args.batch_size < 1 or args.repeats < 1:
        print("plain_round: error: --batch-size and --repeats must be >= 1", file=sys.stderr)
        return 2
    if args.obs < 1 or args.act < 1:
        print("plain_round: error: --obs and --act must be >= 1", file=sys.stderr)
        return 2
    ms = plain_round_ms(batch_size=args.batch_size, repeats=args.repeats, obs=args.obs, act=args.act)
    print(f"plain PyTorch MADDPG round (batch {args.batch_size}, obs {args.obs}, act {args.act}): {ms:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
