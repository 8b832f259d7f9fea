"""Median cost of each part of one update round, on one collected minibatch (a profiling aid).

Builds the :class:`~torchrl_mgspa.training.Trainer` of one of the throughput workloads W1-W3
(``benchmarks/throughput.py``'s ``workload_config``), collects a few batches into its replay buffer,
then times, each ``--repeats`` times after a warm-up, and prints the medians in milliseconds
(with the optimiser steps one round makes, counted by torch's optimiser step hooks):

* ``collect_batch``: one collector batch (env stepping with the exploring policy);
* ``sample``: one ``buffer.sample()``;
* ``critic_step``: ``loss_value`` + backward + optimiser step;
* ``actor_step``: one actor step (RMAAC: the joint actor + state-adversary step when
  ``adversary_update="simultaneous"``), repeated on the SAME minibatch inside
  ``loss.frozen_critic`` as in an update round, so it includes the reuse of the critic's fixed
  first-layer products across a round's steps;
* ``actor_step_fresh``: one actor step on a minibatch seen for the first time (W1/W2's one actor
  step per round);
* ``soft_update``: the target update;
* ``round``: ``Trainer._gradient_round`` (critic step, ``iterations`` actor steps, soft update).

Unlike ``throughput.py`` it runs no training loop. ``critic_step`` and ``actor_step`` repeat what
``Trainer._gradient_round`` does with the Trainer's own step methods; keep them in step with it.
To compare two checkouts part by part, alternate runs with ``PYTHONPATH=<checkout>`` (its package
is then the one timed).

Examples:
    python tools/perf/step_costs.py --workload W3 --algo maddpg
    python tools/perf/step_costs.py --workload W2 --algo maddpg --share-params --other-actions policy --json
    python tools/perf/step_costs.py --workload W3 --algo rmaac --set actor_reg=0
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))  # throughput.py: the workloads

__all__ = ["step_costs", "main"]


def _median_ms(fn, *, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def step_costs(workload: str, algo: str, *, share_params: bool = False, other_actions: str = "buffer",
               batch_size: int = 1024, repeats: int = 50, seed: int = 0,
               overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The medians described in the module docstring, in ms, with the config used (``overrides``:
    further TrainConfig fields, e.g. ``{"actor_reg": 0.0}``)."""
    import torch

    import throughput
    from torchrl_mgspa.training.build import make_collector
    from torchrl_mgspa.training.malloc import tune_malloc
    from torchrl_mgspa.training.trainer import Trainer

    tune_malloc()  # what Trainer.run() does first
    torch.set_num_threads(1)
    w = throughput.WORKLOADS[workload]
    per_batch = w["num_envs"] * throughput.MAX_STEPS
    kw = {"share_params": share_params}
    if other_actions != "buffer":
        kw["other_actions"] = other_actions
    cfg = throughput.workload_config(workload, algo, frames=4 * per_batch, batch_size=batch_size,
                                     buffer_size=max(8 * per_batch, batch_size), seed=seed, **kw)
    if overrides:
        cfg = cfg.replace(**overrides)
    out: dict[str, Any] = {"workload": workload, "algo": algo, "share_params": share_params,
                           "other_actions": other_actions, "batch_size": batch_size, "repeats": repeats,
                           "overrides": dict(overrides or {})}
    with tempfile.TemporaryDirectory(prefix="step_costs_") as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run")
        p = trainer.parts
        collector = make_collector(p.env, p.policy, frames_per_batch=per_batch, device=cfg.device)
        batches = iter(collector)
        for _ in range(3):
            trainer.buffer.extend(trainer._stored(next(batches).reshape(-1)))
        out["collect_batch"] = _median_ms(lambda: next(batches), repeats=max(3, repeats // 10), warmup=1)
        collector.shutdown()
        sample = trainer.buffer.sample()
        out["sample"] = _median_ms(trainer.buffer.sample, repeats=repeats, warmup=5)

        def critic_step():
            value, _ = p.loss.loss_value(sample)
            trainer._step("loss_value", value, "critic")

        simultaneous = "adversary" in p.optimizers and cfg.adversary_update == "simultaneous"

        def actor_step(batch=None):
            batch = sample if batch is None else batch
            if simultaneous:
                actor, _ = p.loss.loss_actor_and_adversary(batch)
                trainer._joint_step("loss_actor", actor, ("actor", "adversary"))
            else:
                actor, _ = p.loss.loss_actor(batch)
                trainer._step("loss_actor", actor, "actor")

        out["critic_step"] = _median_ms(critic_step, repeats=repeats, warmup=5)
        with p.loss.frozen_critic(sample):  # as in the Trainer's rounds: the critic is fixed for the actor steps
            out["actor_step"] = _median_ms(actor_step, repeats=repeats, warmup=5)
        fresh = [trainer.buffer.sample() for _ in range(repeats + 5)]
        out["actor_step_fresh"] = _median_ms(lambda: actor_step(fresh.pop()), repeats=repeats, warmup=5)
        out["soft_update"] = _median_ms(p.updater.step, repeats=repeats, warmup=5)
        out["round"] = _median_ms(lambda: trainer._gradient_round(sample), repeats=max(5, repeats // 2), warmup=3)
        # What one timed round contains: optimiser steps per parameter set, counted on one more round.
        counts: dict[str, int] = {}

        def counter(key):
            def hook(optimizer, args, kwargs):
                counts[key] = counts.get(key, 0) + 1
            return hook

        handles = [opt.register_step_post_hook(counter(key)) for key, opt in p.optimizers.items()]
        try:
            trainer._gradient_round(sample)
        finally:
            for handle in handles:
                handle.remove()
        out["optimizer_steps_per_round"] = counts
        trainer.logger.finish()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workload", choices=("W1", "W2", "W3"), required=True)
    parser.add_argument("--algo", choices=("maddpg", "m3ddpg", "rmaac"), default="maddpg")
    parser.add_argument("--share-params", action="store_true")
    parser.add_argument("--other-actions", choices=("buffer", "policy"), default="buffer")
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a TrainConfig field (numbers and true/false), e.g. --set actor_reg=0")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    overrides: dict[str, Any] = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            print(f"step_costs: error: --set wants FIELD=VALUE, got {item!r}", file=sys.stderr)
            return 2
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    if args.repeats < 1 or args.batch_size < 1:
        print("step_costs: error: --repeats and --batch-size must be >= 1", file=sys.stderr)
        return 2
    try:
        result = step_costs(args.workload, args.algo, share_params=args.share_params, other_actions=args.other_actions,
                            batch_size=args.batch_size, repeats=args.repeats, overrides=overrides)
    except (ValueError, TypeError) as err:
        print(f"step_costs: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        parts = ("collect_batch", "sample", "critic_step", "actor_step", "actor_step_fresh", "soft_update", "round")
        print(f"{args.workload} {args.algo}: " + ", ".join(f"{k} {result[k]:.2f} ms" for k in parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
