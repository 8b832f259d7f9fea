"""Small interleaved microbenchmarks behind single figures of docs/performance.md.

* ``kernels``: elementwise kernels on a ``(3, 1024, 64)`` tensor (the critics' hidden layer at batch
  1024): ``torch.where`` with a scalar and a bool-mask multiply against ``threshold_backward``;
  ``linalg.vector_norm(ord=-inf)`` against ``abs().amin()``; an SVD spectral norm of ``(3, 64, 64)``;
  the first step of ``relu_pass``'s backward as a K=1 batched matmul against an ``expand``.
* ``vjp``: ``FusedMultiAgentMLP.input_vjp`` on CN's actor shape (3 agents, 18 → 64 → 64 → 5, batch
  1024) from a recorded forward and with the forward recomputed.
* ``vmas``: one 60-env VMAS CN step: the raw VMAS env, the same step under ``DirectVmasWrapper``'s
  torch-only random-state swap, VMAS's ``local_seed`` swap around nothing and
  ``numpy.random.get_state`` (two of which it makes per step) alone, torchrl's ``VmasWrapper.step``, the
  package's ``DirectVmasWrapper.step`` over the same VMAS env, the ``TransformedEnv`` that
  ``make_env`` returns, and that env with its submodules pinned as instance attributes (needs the
  ``vmas`` extra).

Every variant of a mode is timed in interleaved blocks (each block runs every variant once), so a
load change hits all of them alike; the median and the minimum over blocks are printed, in µs per
call. One torch thread.

Examples:
    python benchmarks/micro_costs.py kernels
    python benchmarks/micro_costs.py vjp --blocks 15
    python benchmarks/micro_costs.py vmas --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable

__all__ = ["interleaved", "main", "MODES"]


def interleaved(fns: dict[str, Callable[[], object]], *, blocks: int = 15, per: int = 20,
                warmup: int = 3) -> dict[str, dict[str, float]]:
    """``{name: {"median_us", "min_us"}}`` per call, the variants timed in interleaved blocks."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(blocks):
        for name, fn in fns.items():
            t = time.perf_counter()
            for _ in range(per):
                fn()
            times[name].append((time.perf_counter() - t) / per * 1e6)
    return {k: {"median_us": statistics.median(v), "min_us": min(v)} for k, v in times.items()}


def _kernels():
    import torch

    z, up = torch.randn(3, 1024, 64), torch.randn(3, 1024, 64)
    w = torch.randn(3, 64, 64)
    ones, w_out = torch.ones(3, 1024, 1), torch.randn(3, 1, 64)
    return {
        "where(z > 0, up, 0.0)": lambda: torch.where(z > 0, up, 0.0),
        "up * (z > 0)": lambda: up * (z > 0),
        "threshold_backward(up, z, 0)": lambda: torch.ops.aten.threshold_backward(up, z, 0),
        "vector_norm(z, ord=-inf, dim=-1)": lambda: torch.linalg.vector_norm(z, ord=float("-inf"), dim=-1),
        "z.abs().amin(-1)": lambda: z.abs().amin(-1),
        "matrix_norm(W, ord=2) (SVD, 3x64x64)": lambda: torch.linalg.matrix_norm(w, ord=2),
        # relu_pass's first backward step through a one-unit output layer w_out (3, 1, 64)
        "threshold_backward(ones @ w_out, z)": lambda: torch.ops.aten.threshold_backward(ones @ w_out, z, 0),
        "threshold_backward(w_out.expand, z)": lambda: torch.ops.aten.threshold_backward(
            w_out.expand(-1, z.shape[1], -1), z, 0),
    }


def _vjp():
    import torch
    from torch import nn

    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    net = FusedMultiAgentMLP(n_agent_inputs=18, n_agent_outputs=5, n_agents=3, centralized=False,
                             share_params=False, depth=2, num_cells=[64, 64], activation_class=nn.ReLU)
    x, v = torch.randn(1024, 3, 18), torch.randn(1024, 3, 5)
    with torch.no_grad(), net.recording() as recorded:
        net(x)
    return {
        "input_vjp, recorded forward": lambda: net.input_vjp(x, v, recorded),
        "input_vjp, forward recomputed": lambda: net.input_vjp(x, v),
    }


def _vmas():
    from torchrl.envs.libs.vmas import VmasWrapper

    from torchrl_mgspa.envs import make_env

    from numpy.random import get_state as np_get_state

    env = make_env("cn", backend="vmas", num_envs=60, seed=0)
    base = env.base_env  # DirectVmasWrapper
    raw = base._env
    torchrl_wrapper = VmasWrapper(raw, categorical_actions=False, group_map=base.group_map)
    td = env.reset()
    action = env.full_action_spec.rand()
    per_agent = list(action["agent", "action"].unbind(1))

    def through(e):
        def step():
            t = td.clone(False)
            t.update(action)
            e.step(t)
        return step

    # The same env with TransformedEnv's submodules pinned as instance attributes, so that looking
    # them up skips EnvBase.__getattr__ (which calls dir() every time); not done in the package.
    pinned = make_env("cn", backend="vmas", num_envs=60, seed=0)
    for name in ("base_env", "_transform"):
        pinned.__dict__[name] = pinned._modules[name]
    base._direct_plan()
    lean = base.__dict__["_direct_env_step"]  # VMAS's step under the torch-only random-state swap
    from vmas.simulator.environment.environment import Environment, local_seed

    def swap_alone():  # VMAS's local_seed around nothing: its torch + numpy + Python state swap
        with local_seed(Environment.vmas_random_state):
            pass

    return {
        "raw VMAS env.step": lambda: raw.step(per_agent),
        "VMAS env.step, torch-only RNG swap": lambda: lean(per_agent),
        "VMAS local_seed alone": swap_alone,
        "numpy.random.get_state alone": np_get_state,
        "VmasWrapper.step (torchrl)": through(torchrl_wrapper),
        "DirectVmasWrapper.step": through(base),
        "TransformedEnv.step (make_env)": through(env),
        "TransformedEnv.step, submodules pinned": through(pinned),
    }


MODES = {"kernels": _kernels, "vjp": _vjp, "vmas": _vmas}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=tuple(MODES))
    parser.add_argument("--blocks", type=int, default=15)
    parser.add_argument("--per", type=int, default=20, help="calls per variant and block")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.blocks < 1 or args.per < 1:
        print("micro_costs: error: --blocks and --per must be >= 1", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    result = interleaved(MODES[args.mode](), blocks=args.blocks, per=args.per)
    if args.json:
        print(json.dumps({"mode": args.mode, "blocks": args.blocks, "per": args.per, "results": result}))
    else:
        for name, r in result.items():
            print(f"{name:40s} median {r['median_us']:9.1f} µs   min {r['min_us']:9.1f} µs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
