"""Throughput of our training loop (``Trainer``) on issue 6's CN workloads W1-W3.

Every workload is CN (simple_spread, 3 agents, 25-step episodes), batch 1024, 2×64 ReLU, lr 0.01,
γ 0.95, τ 0.01, a 1e6-transition replay buffer, seed 0:

* W1 collection-bound: VMAS, 60 envs, 120k frames, 60 gradient steps per 6000 frames.
* W2 update-bound: the same with 1200 gradient steps per 6000 frames (60k frames).
* W3 the paper's protocol: mpe2, 10k episodes (250k frames), one update round every 100 env
  steps (after the default 1024×25-frame warm-up), each round one critic step and 20 actor steps
  (RMAAC: and 20 state-adversary steps).

What "one gradient step" is (W1/W2): BenchMARL's MADDPG optimizer step, i.e. a FRESH replay
minibatch, one critic update, one actor update, then the soft target update. Our ``Trainer``
does exactly that in one update round when ``critic_steps=1, iterations=1``; so W1 is
``frames_per_update=100`` (6000/60) and W2 ``frames_per_update=5`` (6000/1200), and no
``warmup_frames`` (BenchMARL's ``off_policy_init_random_frames=0``: it trains after its first
batch). Our collector gathers one episode per env per batch (1500 frames on 60 envs) and the
Trainer runs the rounds that are due after each batch, so the number of gradient steps per frame,
and in total, is the same as BenchMARL's (1200 on W1, 12000 on W2).

The run is ``Trainer.run()`` itself (MCAP logging included, checkpoints only at the end, no buffer
checkpoint), instrumented by wrapping its parts: collector iteration (env stepping with the
policy), replay-buffer extend and sample, gradient steps (the update rounds less their sampling
and logging) and logging. Then each part is measured ALONE on fresh components (a bare collector,
a bare buffer filled to the run's average size while it sampled, a bare loop of gradient rounds,
each on a freshly sampled minibatch whose sampling is not timed) on ``--alone-fraction`` of the
run's work and scaled to the run's counts; ``loop_overhead`` is the run's wall time over that sum
of parts minus 1 (issue 6: at most 15 %). By default (``--alone-method interleaved``) those
measurements are made in small blocks BETWEEN the run's collector batches (after each batch, that
fraction of its work; the blocks' time is kept out of the run's), so that the run and its parts
alone see the same machine speed; ``--alone-method after`` measures them after the run (the
earlier method).

Memory: the buffer's size is computed before the run (bytes per stored transition × capacity)
and the whole storage is written once right after its first write (``prefault``), so the peak
RSS (``ru_maxrss``) is that of a FULL 1e6-transition buffer even on a short run; the benchmark
checks the storage's real size against the prediction. The prefault is not part of training, so
``wall_s`` (and every per-second figure) leaves it out; ``wall_incl_prefault_s`` has it.

Examples:
    python benchmarks/throughput.py --workload W1 --algo maddpg
    python benchmarks/throughput.py --workload W2 --algo rmaac --frames 6000 --json
    python benchmarks/throughput.py --workload W3 --algo maddpg --frames 25000 --out w3.json
    python benchmarks/throughput.py --workload W1 --round-costs
    python benchmarks/throughput.py --workload W1 --algo maddpg --profile actor
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["WORKLOADS", "QUICK_FRAMES", "workload_config", "run_workload", "main"]

#: frames, backend, envs and the update schedule of each workload (issue 6)
WORKLOADS: dict[str, dict[str, Any]] = {
    "W1": {"backend": "vmas", "num_envs": 60, "frames": 120_000, "frames_per_update": 100,
           "critic_steps": 1, "iterations": 1, "warmup_frames": 0},
    "W2": {"backend": "vmas", "num_envs": 60, "frames": 60_000, "frames_per_update": 5,
           "critic_steps": 1, "iterations": 1, "warmup_frames": 0},
    # 4 serial mpe2 envs: one collector batch = 4 episodes = 100 frames = exactly one update round.
    "W3": {"backend": "mpe2", "num_envs": 4, "frames": 250_000, "frames_per_update": 100,
           "critic_steps": 1, "iterations": 20, "warmup_frames": 1024 * 25},
}
#: ``--quick`` sizes, the ones peer_benchmarl.py's --quick gives BenchMARL (W1 12k, W2 3k frames)
QUICK_FRAMES = {"W1": 12_000, "W2": 3_000, "W3": 2_000}
MAX_STEPS = 25


def _log(msg: str) -> None:
    print(f"[throughput] {msg}", file=sys.stderr, flush=True)


def workload_config(workload: str, algo: str, *, frames: int | None = None, batch_size: int = 1024,
                    buffer_size: int = 1_000_000, seed: int = 0, warmup_frames: int | None = None,
                    adversary_update: str = "simultaneous", share_params: bool = False,
                    other_actions: str = "buffer"):
    """The :class:`~torchrl_mgspa.training.TrainConfig` of ``workload`` for ``algo``.

    Args:
        workload: ``"W1"``, ``"W2"`` or ``"W3"``.
        algo: ``"maddpg"``, ``"m3ddpg"`` or ``"rmaac"``.

    Keyword Args:
        frames: run length; rounded down to whole collector batches (``num_envs`` × 25 frames).
        batch_size / buffer_size / seed: as in TrainConfig.
        warmup_frames: overrides the workload's warm-up (toy runs of W3).
        adversary_update: RMAAC's ``"simultaneous"`` (default, as TrainConfig) or ``"sequential"`` actor and
            state-adversary steps (TrainConfig.adversary_update).
        share_params / other_actions: as in TrainConfig (BenchMARL's MADDPG: ``True`` / ``"policy"``).
    """
    from torchrl_mgspa.training import TrainConfig

    if workload not in WORKLOADS:
        raise ValueError(f"workload must be one of {', '.join(WORKLOADS)}; got {workload!r}")
    w = WORKLOADS[workload]
    frames = w["frames"] if frames is None else frames
    per_batch = w["num_envs"] * MAX_STEPS
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < per_batch:
        raise ValueError(f"frames must be an integer >= {per_batch} (one batch of {workload}); got {frames!r}")
    episodes = (frames // per_batch) * w["num_envs"]
    return TrainConfig(
        algo=algo, scenario="cn", backend=w["backend"], num_envs=w["num_envs"], episodes=episodes,
        max_steps=MAX_STEPS, seed=seed, lr=0.01, gamma=0.95, tau=0.01, batch_size=batch_size,
        buffer_size=buffer_size, hidden=64, depth=2, iterations=w["iterations"],
        critic_steps=w["critic_steps"], frames_per_update=w["frames_per_update"],
        warmup_frames=w["warmup_frames"] if warmup_frames is None else warmup_frames,
        checkpoint_every=0, save_buffer=False,
        adversary_update=adversary_update,
        share_params=share_params,
        **({"other_actions": other_actions} if other_actions != "buffer" else {}),
    )


class _Clock:
    """Accumulates wall time per named part."""

    def __init__(self) -> None:
        self.t: dict[str, float] = {}
        self.n: dict[str, int] = {}

    @contextlib.contextmanager
    def part(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.t[name] = self.t.get(name, 0.0) + time.perf_counter() - t0
            self.n[name] = self.n.get(name, 0) + 1

    def wrap(self, name: str, fn):
        def wrapped(*args, **kwargs):
            with self.part(name):
                return fn(*args, **kwargs)

        return wrapped


def _rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def _storage_tensors(buffer):
    storage = buffer.storage._storage
    return [t for t in storage.values(True, True)]


def _prefault(buffer, written: int) -> None:
    """Writes zeros into the not-yet-used slots so the whole preallocated storage is resident.

    torch.empty only reserves address space; without this a short run's RSS would show only the
    slots it filled. Slots past the write cursor are never sampled before they are written.
    """
    for t in _storage_tensors(buffer):
        t[written:].zero_()


#: TensorDictReplayBuffer writes each transition's storage index (int64) into the storage too
RB_INDEX_BYTES = 8


def stored_bytes_per_transition(td) -> int:
    """Bytes of one stored transition (``td``: a batch of transitions as the Trainer hands them to
    the buffer), plus the buffer's own int64 ``index`` entry."""
    n = td.numel()
    return sum(v.numel() * v.element_size() for v in td.values(True, True)) // n + RB_INDEX_BYTES


def _collector_class(clock: _Clock, between=None):
    from torchrl.collectors import Collector

    class TimedCollector(Collector):
        # Times every batch the Trainer pulls: env stepping with the policy, as the loop sees it.
        # ``between(k)`` runs when the loop asks for batch k + 1 after handling k batches (the
        # interleaved parts-alone blocks; their time is kept out of the run's).
        def __iter__(self):
            it = super().__iter__()
            done = 0
            while True:
                if between is not None and done:
                    between(done)
                with clock.part("collect"):
                    try:
                        batch = next(it)
                    except StopIteration:
                        return
                done += 1
                yield batch

    return TimedCollector


@contextlib.contextmanager
def _own_random_state():
    """Runs the block with the global torch, numpy and Python random states put back afterwards, and
    VMAS's own (one list on its Environment class, shared by every VMAS env of the process), so
    that the interleaved measurements leave the run's random streams (buffer sampling, exploration,
    the envs) exactly as without them: the run trains as a plain run does, to the last bit."""
    import random

    import numpy as np
    import torch

    vmas_env = sys.modules.get("vmas.simulator.environment.environment")
    vmas_state = getattr(getattr(vmas_env, "Environment", None), "vmas_random_state", None)
    states = torch.get_rng_state(), np.random.get_state(), random.getstate()
    saved_vmas = list(vmas_state) if vmas_state is not None else None
    try:
        yield
    finally:
        torch.set_rng_state(states[0])
        np.random.set_state(states[1])
        random.setstate(states[2])
        if vmas_state is not None:
            vmas_state[:] = saved_vmas  # in place: VMAS's local_seed holds this very list


class _InterleavedAlone:
    """The parts of the loop measured ALONE, in small blocks BETWEEN the run's collector batches.

    This machine's speed drifts by tens of percent within minutes, so parts measured alone after
    the run (:func:`_parts_alone`) are compared with a run made at another speed; here the
    measurements are spread over the whole run. Fresh components are built before the run (their
    own env and policy, buffer, loss and optimisers; a Trainer that is not run; one untimed batch
    collected into the bare buffer). After each batch of the run, ``fraction`` of that batch's
    work is due: every ``1/fraction``-th batch one collector batch (env stepping with the policy)
    and its buffer extend, and ``fraction`` of the update rounds the run made for that batch
    (carried over as a credit: W1 1.5 rounds a batch at 10 %, W2 30, W3 one every 10 batches),
    each a timed ``buffer.sample()`` and a timed ``Trainer._gradient_round`` on that minibatch.
    Before sampling, the bare buffer is topped up (untimed, with its own batches again) to the run
    buffer's current size, so both sample from as many transitions. Each part's mean per call is
    scaled to the run's counts. The blocks' time is not the run's (``excluded_s``). Building the
    components and every block run under :func:`_own_random_state`.
    """

    def __init__(self, cfg, fraction: float, out_dir: Path, run_buffer) -> None:
        with _own_random_state():
            self._build(cfg, fraction, out_dir, run_buffer)

    def _build(self, cfg, fraction: float, out_dir: Path, run_buffer) -> None:
        from torchrl_mgspa.training.build import make_buffer, make_collector, stored_aliases
        from torchrl_mgspa.training.trainer import Trainer

        self.fraction = fraction
        self.run_buffer = run_buffer
        self.trainer = Trainer(cfg, out_dir)  # fresh parts; its _gradient_round is the loop's own
        p = self.trainer.parts
        per_batch = cfg.num_envs * cfg.max_steps
        self.collector = make_collector(p.env, p.policy, frames_per_batch=per_batch, device=cfg.device)
        self.batches = iter(self.collector)
        # as large as the run's buffer can get in this run (the 1e6 capacity is not reached here)
        capacity = min(cfg.buffer_size, max(cfg.episodes * cfg.max_steps, cfg.batch_size))
        self.buffer = make_buffer(cfg.replace(buffer_size=capacity),
                                  aliases=stored_aliases(p.env, self.trainer._stored_key_list()))
        # one untimed batch: the storage's allocation (the run's first extend pays it, and its
        # prefault, outside the extends scaled below) and data for the first top-up
        self.stored = [self.trainer._stored(next(self.batches).reshape(-1))]
        self.buffer.extend(self.stored[0])
        _prefault(self.buffer, len(self.buffer))
        self.t = {"collect": 0.0, "extend": 0.0, "sample": 0.0, "round": 0.0}
        self.n = {k: 0 for k in self.t}
        self.excluded_s = 0.0
        self.blocks = 0
        self._last_rounds = 0
        self._collect_credit = 0.0
        self._round_credit = 0.0

    def between(self, done: int, run_rounds: int) -> None:
        rounds_now = run_rounds - self._last_rounds  # the rounds the run made for its latest batch
        self._last_rounds = run_rounds
        self._collect_credit += self.fraction
        self._round_credit += self.fraction * rounds_now
        collect = self._collect_credit >= 1.0 - 1e-9
        rounds = int(self._round_credit + 1e-9)
        if not collect and not rounds:
            return
        self._collect_credit -= 1.0 if collect else 0.0
        self._round_credit -= rounds
        t_start = time.perf_counter()
        with _own_random_state():
            self._block(collect, rounds)
        self.blocks += 1
        self.excluded_s += time.perf_counter() - t_start

    def _block(self, collect: bool, rounds: int) -> None:
        if collect:
            t0 = time.perf_counter()
            batch = next(self.batches)
            self.t["collect"] += time.perf_counter() - t0
            self.n["collect"] += 1
            stored = self.trainer._stored(batch.reshape(-1))
            t0 = time.perf_counter()
            self.buffer.extend(stored)
            self.t["extend"] += time.perf_counter() - t0
            self.n["extend"] += 1
            self.stored.append(stored)
        if not rounds:
            return
        i = 0
        while len(self.buffer) < len(self.run_buffer):  # untimed top-up to the run's fill
            self.buffer.extend(self.stored[i % len(self.stored)])
            i += 1
        for _ in range(rounds if len(self.buffer) >= self.trainer.config.batch_size else 0):
            t0 = time.perf_counter()
            minibatch = self.buffer.sample()
            t1 = time.perf_counter()
            self.trainer._gradient_round(minibatch)
            t2 = time.perf_counter()
            self.t["sample"] += t1 - t0
            self.t["round"] += t2 - t1
            self.n["sample"] += 1
            self.n["round"] += 1

    def result(self, run: dict[str, Any]) -> dict[str, Any]:
        def scaled(part: str, count: int) -> float:
            return self.t[part] / self.n[part] * count if self.n[part] else 0.0

        counts = run["counts"]
        n_batches = counts.get("on_batch", 0)
        rounds = run["update_rounds"]
        extend_s = scaled("extend", max(0, counts.get("buffer_extend", 0) - 1))
        sample_s = scaled("sample", counts.get("buffer_sample", 0))
        parts = {"env_with_policy_s": scaled("collect", n_batches), "buffer_s": extend_s + sample_s,
                 "gradient_s": scaled("round", rounds)}
        return {"method": "interleaved", "fraction": self.fraction, "blocks": self.blocks,
                "batches_measured": self.n["collect"],
                "rounds_measured": self.n["round"], "excluded_s": self.excluded_s,
                "parts_s": parts, "sum_s": sum(parts.values())}

    def close(self) -> None:
        self.collector.shutdown()
        self.trainer.logger.finish()


def _instrumented_run(cfg, out_dir: Path, *, interleaved_fraction: float = 0.0) -> dict[str, Any]:
    import torch

    import torchrl_mgspa.training.build as build_mod
    import torchrl_mgspa.training.trainer as trainer_mod
    from torchrl_mgspa.training.trainer import Trainer

    clock = _Clock()
    t0 = time.perf_counter()
    trainer = Trainer(cfg, out_dir)
    setup_s = time.perf_counter() - t0
    buf = trainer.buffer
    alone, alone_rss = None, 0
    if interleaved_fraction > 0:
        # built before the run (not timed) and before the buffer's memory is counted
        rss0 = _rss_bytes()
        alone = _InterleavedAlone(cfg, interleaved_fraction, out_dir.parent / "alone", buf)
        alone_rss = _rss_bytes() - rss0
    rss_before_buffer = _rss_bytes()
    mem: dict[str, Any] = {}
    extend, sample = buf.extend, buf.sample

    def timed_extend(data, *a, **k):
        first = not mem
        if first:
            # what the storage will hold: the data after the buffer's own transform (AliasedEntries
            # stores a copy of an entry once), computed before the write
            transform = getattr(buf, "_transform", None)
            stored = transform.inv(data) if transform is not None and len(transform) else data
            mem["bytes_per_transition"] = stored_bytes_per_transition(stored)
            mem["predicted_buffer_bytes"] = mem["bytes_per_transition"] * cfg.buffer_size
        with clock.part("buffer_extend"):
            out = extend(data, *a, **k)
        if first:
            with clock.part("prefault"):
                _prefault(buf, len(buf))
            mem["allocated_buffer_bytes"] = sum(t.numel() * t.element_size() for t in _storage_tensors(buf))
            mem["rss_delta_after_prefault_bytes"] = _rss_bytes() - rss_before_buffer
        return out

    buf.extend = timed_extend
    buf.sample = clock.wrap("buffer_sample", sample)
    trainer._update_round = clock.wrap("update_round", trainer._update_round)
    trainer._on_batch = clock.wrap("on_batch", trainer._on_batch)
    trainer.logger.log_episode = clock.wrap("log", trainer.logger.log_episode)
    trainer.logger.log_update = clock.wrap("log_update", trainer.logger.log_update)
    trainer.save_checkpoint = clock.wrap("checkpoint", trainer.save_checkpoint)
    # The Trainer builds its collector with build.make_collector, which looks Collector up in build
    # (an older checkout's Trainer built it itself: patched there too, for A/B runs of checkouts).
    timed = _collector_class(clock, None if alone is None else (lambda done: alone.between(done, trainer.rounds)))
    patched = [m for m in (build_mod, trainer_mod) if hasattr(m, "Collector")]
    originals = [m.Collector for m in patched]
    for m in patched:
        m.Collector = timed
    try:
        t1 = time.perf_counter()
        summary = trainer.run()
        wall = time.perf_counter() - t1
    finally:
        for m, c in zip(patched, originals):
            m.Collector = c
        if alone is not None:
            alone.close()
    interleaved = None
    if alone is not None:
        wall -= alone.excluded_s  # the blocks are not the run's time
        interleaved = alone.result({"counts": dict(clock.n), "update_rounds": int(trainer.rounds)})
    mem["peak_rss_bytes"] = _peak_rss_bytes()  # before the parts-alone phase builds more
    if alone is not None:
        # the interleaved parts-alone components live beside the run: their share of the peak
        mem["peak_includes_parts_alone"] = True
        mem["rss_of_parts_alone_components_bytes"] = alone_rss  # at construction (the env, networks)
        mem["parts_alone_buffer_bytes"] = (sum(t.numel() * t.element_size() for t in _storage_tensors(alone.buffer))
                                           if len(alone.buffer) else 0)
    t = clock.t
    gradient = t.get("update_round", 0.0) - t.get("buffer_sample", 0.0) - t.get("log_update", 0.0)
    logging = t.get("log", 0.0) + t.get("log_update", 0.0) + t.get("checkpoint", 0.0)
    split = {
        "env_with_policy_s": t.get("collect", 0.0),
        "buffer_s": t.get("buffer_extend", 0.0) + t.get("buffer_sample", 0.0),
        "gradient_s": gradient,
        "logging_s": logging,
        "prefault_s": t.get("prefault", 0.0),
    }
    split["other_s"] = wall - sum(split.values())
    n_last = cfg.num_envs
    recent = list(trainer.recent)
    return {
        "wall_s": wall, "setup_s": setup_s, "split": split, "counts": dict(clock.n),
        "frames": int(trainer.frames), "episodes": int(trainer.episodes), "update_rounds": int(trainer.rounds),
        "final_mean_episode_reward": (sum(recent[-n_last:]) / len(recent[-n_last:])) if recent else None,
        "first_mean_episode_reward": None, "memory": mem, "summary_recent_mean": summary["recent_mean_reward"],
        "torch_threads": torch.get_num_threads(), "_trainer": trainer, "parts_alone_interleaved": interleaved,
    }


def _parts_alone(cfg, run: dict[str, Any], fraction: float) -> dict[str, Any]:
    """Each part on fresh components, on ``fraction`` of the run's work, scaled to the run's counts."""
    from torchrl_mgspa.training.build import make_buffer, make_collector, stored_aliases
    from torchrl_mgspa.training.trainer import Trainer

    with tempfile.TemporaryDirectory(prefix="throughput_alone_") as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run")  # fresh parts; its _step is the loop's own step
        p = trainer.parts
        per_batch = cfg.num_envs * cfg.max_steps
        n_batches = run["counts"].get("on_batch", 0)
        k_batches = max(1, min(n_batches, math.ceil(n_batches * fraction)))
        collector = make_collector(p.env, p.policy, frames_per_batch=per_batch, device=cfg.device)
        batches = []
        it = iter(collector)
        t0 = time.perf_counter()
        for _ in range(k_batches):
            batches.append(next(it))
        collect_s = (time.perf_counter() - t0) * n_batches / k_batches
        collector.shutdown()
        stored = [b.reshape(-1) for b in batches]
        stored = [trainer._stored(b) for b in stored]  # what the Trainer's buffer keeps

        buf = make_buffer(cfg, aliases=stored_aliases(p.env, trainer._stored_key_list()))  # the Trainer's buffer
        buf.extend(stored[0])
        _prefault(buf, len(buf))
        rounds = run["update_rounds"]
        k_rounds = max(1, math.ceil(rounds * fraction)) if rounds else 0
        t0 = time.perf_counter()
        for i in range(k_batches - 1):
            buf.extend(stored[1 + i])
        extend_s = (time.perf_counter() - t0) * (n_batches - 1) / max(1, k_batches - 1) if k_batches > 1 else 0.0
        # Sample from as many transitions as the run's buffer held on average while it sampled (it
        # grows from the warm-up to the last batch): a buffer of only the measured fraction's
        # batches is several times smaller, and sampling 1024 random rows from it is faster (cache
        # and TLB), which would understate the part.
        fill = min(buf._storage.max_size, (max(cfg.warmup_frames, per_batch) + n_batches * per_batch) // 2)
        i = 0
        while len(buf) < fill:  # untimed: the same collected transitions again
            buf.extend(stored[i % len(stored)])
            i += 1
        n_sampled_from = len(buf)
        t0 = time.perf_counter()
        for _ in range(k_rounds):
            batch = buf.sample()
        sample_s = (time.perf_counter() - t0) * rounds / k_rounds if k_rounds else 0.0

        gradient_s = 0.0
        if k_rounds:
            # The loop's own gradient round (Trainer._gradient_round), each on a freshly sampled
            # minibatch (sampled untimed) as in the run, not all on one minibatch.
            for _ in range(k_rounds):
                batch = buf.sample()
                t0 = time.perf_counter()
                trainer._gradient_round(batch)
                gradient_s += time.perf_counter() - t0
            gradient_s *= rounds / k_rounds
        trainer.logger.finish()
    parts = {"env_with_policy_s": collect_s, "buffer_s": extend_s + sample_s, "gradient_s": gradient_s}
    return {"fraction": fraction, "batches_measured": k_batches, "rounds_measured": k_rounds,
            "buffer_fill_target": fill, "buffer_fill": n_sampled_from, "parts_s": parts, "sum_s": sum(parts.values())}


def run_workload(workload: str, algo: str, *, frames: int | None = None, batch_size: int = 1024,
                 buffer_size: int = 1_000_000, seed: int = 0, alone_fraction: float = 0.1,
                 warmup_frames: int | None = None, threads: int | None = 1,
                 adversary_update: str = "simultaneous", share_params: bool = False,
                 other_actions: str = "buffer", alone_method: str = "interleaved") -> dict[str, Any]:
    """Runs one workload and returns the result record (see the module docstring). ``alone_method``:
    ``"interleaved"`` (the parts alone in blocks between the run's batches, :class:`_InterleavedAlone`)
    or ``"after"`` (after the run, :func:`_parts_alone`: the method of the earlier sessions)."""
    import torch

    if alone_method not in ("interleaved", "after"):
        raise ValueError(f"alone_method must be 'interleaved' or 'after', got {alone_method!r}")
    if threads is not None:
        # 2 cores shared by several processes: one intra-op thread avoids oversubscription, and
        # these 64-wide matmuls are too small to gain from a second thread.
        torch.set_num_threads(threads)
    cfg = workload_config(workload, algo, frames=frames, batch_size=batch_size, buffer_size=buffer_size,
                          seed=seed, warmup_frames=warmup_frames, adversary_update=adversary_update,
                          share_params=share_params, other_actions=other_actions)
    with tempfile.TemporaryDirectory(prefix="throughput_") as tmp:
        interleave = alone_fraction if alone_method == "interleaved" else 0.0
        run = _instrumented_run(cfg, Path(tmp) / "run", interleaved_fraction=interleave)
        trainer = run.pop("_trainer")
        per_round = cfg.critic_steps + cfg.iterations * (2 if "state_adversary" in trainer.parts.optimizers else 1)
        # (simultaneous: 2 optimizer steps from one backward, still counted as 2)
        alone = run.pop("parts_alone_interleaved")
        if alone is None and alone_fraction > 0:
            alone = _parts_alone(cfg, run, alone_fraction)
            alone["method"] = "after"
    # The prefault is this benchmark's own step (the Trainer never writes unused buffer slots), done
    # only so that the peak RSS is a full buffer's: it is left out of the training wall time that
    # the throughput figures use, and reported beside it.
    wall_incl_prefault = run["wall_s"]
    wall = wall_incl_prefault - run["split"]["prefault_s"]
    mem = run["memory"]
    mem["peak_rss_bytes_incl_parts_alone"] = _peak_rss_bytes()
    peak = mem["peak_rss_bytes"]
    mem["predicted_matches_allocated"] = mem.get("predicted_buffer_bytes") == mem.get("allocated_buffer_bytes")
    mem["peak_rss_under_3GiB"] = peak < 3 * 2**30
    split = run["split"]
    result = {
        "ours": "torchrl_mgspa",
        "workload": workload,
        "algo": algo,
        "adversary_update": getattr(cfg, "adversary_update", "sequential") if algo == "rmaac" else None,
        "share_params": share_params,
        "other_actions": other_actions,
        "malloc_tuning": _malloc_tuning(),
        "frames": run["frames"],
        "episodes": run["episodes"],
        "wall_s": wall,
        "wall_incl_prefault_s": wall_incl_prefault,
        "frames_per_s": run["frames"] / wall,
        "update_rounds": run["update_rounds"],
        "optimizer_steps": run["update_rounds"] * per_round,
        # One "gradient step" as BenchMARL counts it: one update round (W1/W2: one critic + one
        # actor step on a fresh minibatch; W3: one critic + 20 actor steps).
        "gradient_steps_per_s": run["update_rounds"] / wall,
        "optimizer_steps_per_s": run["update_rounds"] * per_round / wall,
        "final_mean_episode_reward": run["final_mean_episode_reward"],
        "setup_s": run["setup_s"],
        "split_s": split,
        "split_fraction": {k: v / wall for k, v in split.items()},
        "parts_alone": alone,
        "loop_overhead": (wall / alone["sum_s"] - 1.0) if alone and alone["sum_s"] > 0 else None,
        "memory": mem,
        "torch_threads": run["torch_threads"],
        "config": cfg.to_dict(),
        "machine": {"nproc": os.cpu_count(), "cpu_model": _cpu_model(), "python": platform.python_version(),
                    "loadavg_at_end": os.getloadavg()},
        "versions": _versions(),
    }
    return result


ALGO_VARIANTS = (("maddpg", "sequential"), ("m3ddpg", "sequential"), ("rmaac", "sequential"),
                 ("rmaac", "simultaneous"))


def round_costs(workload: str, *, blocks: int = 5, rounds_per_block: int = 10, batches_per_block: int = 1,
                batch_size: int = 1024, seed: int = 0, threads: int | None = 1,
                same_minibatch: bool = False) -> dict[str, Any]:
    """Per-algorithm cost of one update round and one collector batch, measured INTERLEAVED.

    Whole runs of different algorithms, one after the other, see different machine load (this
    machine is shared); here one process builds every algorithm's Trainer and times them in
    alternating blocks (maddpg, m3ddpg, rmaac, rmaac-simultaneous, maddpg, ...), so a load change
    hits all of them alike. Each block runs ``rounds_per_block`` of the loop's own
    ``Trainer._gradient_round`` and ``batches_per_block`` collector batches. Each round of a block
    takes its own replay minibatch (``rounds_per_block`` of them drawn in advance, the same ones in
    every block), as every round of a run samples a fresh one; ``same_minibatch=True`` times every
    round on ONE minibatch (the method before, which keeps that minibatch in the caches). The
    workload cost of an algorithm is then ``batches × batch cost + rounds × round cost`` with the
    workload's counts; ``ratio_vs_maddpg`` compares those.
    """
    import statistics

    import torch

    from torchrl_mgspa.training.build import make_collector
    from torchrl_mgspa.training.trainer import Trainer

    if threads is not None:
        torch.set_num_threads(threads)
    w = WORKLOADS[workload]
    per_batch = w["num_envs"] * MAX_STEPS
    n_batches = w["frames"] // per_batch
    n_rounds = w["frames"] // w["frames_per_update"]
    setups = {}
    with tempfile.TemporaryDirectory(prefix="round_costs_") as tmp:
        for algo, mode in ALGO_VARIANTS:
            name = algo if algo != "rmaac" else f"rmaac-{mode}"
            cfg = workload_config(workload, algo, frames=per_batch * 2, batch_size=batch_size,
                                  buffer_size=max(4 * per_batch, batch_size), seed=seed, adversary_update=mode)
            trainer = Trainer(cfg, Path(tmp) / name)
            p = trainer.parts
            collector = make_collector(p.env, p.policy, frames_per_batch=per_batch, device=cfg.device)
            it = iter(collector)
            trainer.buffer.extend(trainer._stored(next(it).reshape(-1)))
            first = trainer.buffer.sample()
            samples = [first] * rounds_per_block if same_minibatch else \
                [first] + [trainer.buffer.sample() for _ in range(rounds_per_block - 1)]
            setups[name] = (trainer, collector, it, samples)
            trainer._gradient_round(first)  # warm-up
        times: dict[str, dict[str, list[float]]] = {n: {"round": [], "batch": []} for n in setups}
        for _ in range(blocks):
            for name, (trainer, _, it, samples) in setups.items():
                t0 = time.perf_counter()
                for batch in samples:
                    trainer._gradient_round(batch)
                times[name]["round"].append((time.perf_counter() - t0) / rounds_per_block)
                t0 = time.perf_counter()
                for _ in range(batches_per_block):
                    next(it)
                times[name]["batch"].append((time.perf_counter() - t0) / batches_per_block)
        for trainer, collector, _, _ in setups.values():
            collector.shutdown()
            trainer.logger.finish()
    out: dict[str, Any] = {"workload": workload, "blocks": blocks, "rounds_per_block": rounds_per_block,
                           "same_minibatch": same_minibatch,
                           "batches_per_block": batches_per_block, "workload_batches": n_batches,
                           "workload_rounds": n_rounds, "algos": {}}
    for name, t in times.items():
        r, b = statistics.median(t["round"]), statistics.median(t["batch"])
        out["algos"][name] = {"round_s_median": r, "round_s_min": min(t["round"]), "batch_s_median": b,
                              "batch_s_min": min(t["batch"]), "workload_s": n_batches * b + n_rounds * r}
    base = out["algos"]["maddpg"]
    for a in out["algos"].values():
        a["ratio_vs_maddpg"] = a["workload_s"] / base["workload_s"]
        a["round_ratio_vs_maddpg"] = a["round_s_median"] / base["round_s_median"]
    return out


def profile_steps(workload: str, algo: str, part: str, *, steps: int = 20, batch_size: int = 1024,
                  top: int = 25, threads: int | None = 1, share_params: bool = False) -> str:
    """cProfile of ``steps`` optimiser steps of one loss (``part``: ``value``, ``actor`` or
    ``adversary``) on one 1024 minibatch of a collected batch, after 3 warm-up steps, or
    (``part="collect"``) of 3 collector batches after one; returns the pstats table (internal time,
    cumulative for ``collect``). Runs on older checkouts too (``PYTHONPATH=<checkout>``)."""
    import cProfile
    import io
    import pstats

    import torch

    from torchrl_mgspa.training.build import make_collector
    from torchrl_mgspa.training.trainer import Trainer

    if threads is not None:
        torch.set_num_threads(threads)
    w = WORKLOADS[workload]
    per_batch = w["num_envs"] * MAX_STEPS
    cfg = workload_config(workload, algo, frames=2 * per_batch, batch_size=batch_size,
                          buffer_size=max(4 * per_batch, batch_size),
                          **({"share_params": True} if share_params else {}))
    with tempfile.TemporaryDirectory(prefix="profile_") as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run")
        p = trainer.parts
        collector = make_collector(p.env, p.policy, frames_per_batch=per_batch, device=cfg.device)
        batches = iter(collector)
        batch = next(batches).reshape(-1)
        if part == "collect":
            prof = cProfile.Profile()
            prof.enable()
            for _ in range(3):
                next(batches)
            prof.disable()
            collector.shutdown()
            trainer.logger.finish()
            out = io.StringIO()
            pstats.Stats(prof, stream=out).sort_stats("cumtime").print_stats(top)
            return out.getvalue()
        collector.shutdown()
        stored = getattr(trainer, "_stored", None)
        trainer.buffer.extend(stored(batch) if stored else batch.exclude("collector"))
        sample = trainer.buffer.sample()
        fn, opt = {"value": ("loss_value", "critic"), "actor": ("loss_actor", "actor"),
                   "adversary": ("loss_adversary", "adversary")}[part]
        if opt not in p.optimizers:
            raise ValueError(f"--profile {part} needs an algorithm with that loss; {algo} has {sorted(p.optimizers)}")

        def step():
            loss, _ = getattr(p.loss, fn)(sample)
            trainer._step(fn, loss, opt)

        # Actor and state-adversary steps run as in a round of the Trainer, whose critic is fixed for them.
        with contextlib.nullcontext() if part == "value" else p.loss.frozen_critic(sample):
            for _ in range(3):
                step()
            prof = cProfile.Profile()
            prof.enable()
            for _ in range(steps):
                step()
            prof.disable()
        trainer.logger.finish()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(top)
    return out.getvalue()


def _malloc_tuning() -> dict | None:
    try:
        from torchrl_mgspa.training.malloc import tune_malloc
    except ImportError:  # an older checkout on PYTHONPATH
        return None
    return tune_malloc()  # idempotent: what Trainer.run() applied


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("torch", "torchrl", "tensordict", "vmas", "mpe2"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


def _print_human(r: dict[str, Any]) -> None:
    gib = 2**30
    print(f"{r['workload']} {r['algo']}: {r['frames']} frames in {r['wall_s']:.1f} s = "
          f"{r['frames_per_s']:.0f} frames/s, {r['update_rounds']} update rounds = "
          f"{r['gradient_steps_per_s']:.1f} gradient steps/s ({r['optimizer_steps_per_s']:.1f} optimizer steps/s)")
    print(f"  final mean episode reward {r['final_mean_episode_reward']}")
    print("  split: " + ", ".join(f"{k[:-2]} {v:.2f} s ({100 * r['split_fraction'][k]:.0f}%)"
                                  for k, v in r["split_s"].items()))
    a = r["parts_alone"]
    if a:
        print("  parts alone ({}, scaled from {:.0%}): ".format(a.get("method", "after"), a["fraction"])
              + ", ".join(f"{k[:-2]} {v:.2f} s" for k, v in a["parts_s"].items())
              + f"; sum {a['sum_s']:.2f} s -> loop overhead {100 * r['loop_overhead']:+.1f}% (goal <= 15%)")
    m = r["memory"]
    if "predicted_buffer_bytes" in m:
        print(f"  buffer: {m['bytes_per_transition']} B/transition x {r['config']['buffer_size']} = "
              f"{m['predicted_buffer_bytes'] / gib:.3f} GiB predicted, {m['allocated_buffer_bytes'] / gib:.3f} GiB "
              f"allocated, RSS +{m['rss_delta_after_prefault_bytes'] / gib:.3f} GiB once written")
    extra = (f" (incl. the interleaved parts-alone components: {m['rss_of_parts_alone_components_bytes'] / gib:.3f} "
             f"GiB built, a {m['parts_alone_buffer_bytes'] / gib:.3f} GiB buffer; --alone-fraction 0 for the run alone)"
             ) if m.get("peak_includes_parts_alone") else ""
    print(f"  peak RSS {m['peak_rss_bytes'] / gib:.3f} GiB{extra} (goal < 3 GiB), torch threads {r['torch_threads']}")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workload", required=True, choices=sorted(WORKLOADS))
    parser.add_argument("--algo", default="maddpg", choices=("maddpg", "m3ddpg", "rmaac"))
    parser.add_argument("--frames", type=int, default=None, help="override the workload's length (toy runs)")
    parser.add_argument("--quick", action="store_true", help="peer_benchmarl.py's toy sizes (W1 12k, W2 3k frames)")
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--buffer-size", type=int, default=1_000_000)
    parser.add_argument("--warmup-frames", type=int, default=None, help="override the warm-up (W3 toy runs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--share-params", action="store_true",
                        help="one network per group (BenchMARL's MADDPG default) instead of one per agent")
    parser.add_argument("--adversary-update", choices=("sequential", "simultaneous"), default="simultaneous",
                        help="RMAAC's actor/state-adversary steps (TrainConfig.adversary_update)")
    parser.add_argument("--other-actions", choices=("buffer", "policy"), default="buffer",
                        help="MADDPG's actor loss: the other agents' actions from the sample (Lowe et al.) or "
                             "from their current policies (BenchMARL's MADDPG; TrainConfig.other_actions)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--alone-fraction", type=float, default=0.1,
                        help="share of the run's work measured again part by part (0 disables)")
    parser.add_argument("--alone-method", choices=("interleaved", "after"), default="interleaved",
                        help="the parts alone in blocks between the run's batches (default) or after the run")
    parser.add_argument("--round-costs", action="store_true",
                        help="instead of a run: every algorithm's round and batch cost, interleaved (see round_costs)")
    parser.add_argument("--blocks", type=int, default=5, help="--round-costs: alternating blocks per algorithm")
    parser.add_argument("--same-minibatch", action="store_true",
                        help="--round-costs: every round on one minibatch (the method before; default: a minibatch per round)")
    parser.add_argument("--rounds-per-block", type=int, default=10,
                        help="--round-costs: update rounds timed per algorithm and block (fewer: finer interleaving)")
    parser.add_argument("--profile", choices=("value", "actor", "adversary", "collect"), default=None,
                        help="instead of a run: cProfile of 20 steps of this loss, or of 3 collector batches (see profile_steps)")
    parser.add_argument("--json", action="store_true", help="print one JSON line (the result) on stdout")
    parser.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")
    args = parser.parse_args(argv)
    if args.frames is not None and args.quick:
        parser.error("--frames and --quick are exclusive")
    if not 0 <= args.alone_fraction <= 1:
        parser.error(f"--alone-fraction must be in [0, 1], got {args.alone_fraction}")
    if args.threads < 0:
        parser.error(f"--threads must be >= 0, got {args.threads}")
    return args


def _emit(record: dict[str, Any], args: argparse.Namespace) -> bool:
    """Writes ``record`` to ``--out`` and, with ``--json``, prints it; True when a human summary is due."""
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")
    if args.json:
        print(json.dumps(record), flush=True)
    return not args.json


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    try:  # what Trainer.run() does first; here for --round-costs / --profile too (absent in old checkouts)
        from torchrl_mgspa.training.malloc import tune_malloc
    except ImportError:
        pass
    else:
        tune_malloc()
    frames = QUICK_FRAMES[args.workload] if args.quick else args.frames
    if args.profile is not None:
        try:
            with contextlib.redirect_stdout(sys.stderr):
                table = profile_steps(args.workload, args.algo, args.profile, batch_size=args.batch_size,
                                      threads=args.threads or None, share_params=args.share_params)
        except ValueError as err:
            print(f"throughput: error: {err}", file=sys.stderr)
            return 2
        print(table)
        return 0
    if args.round_costs:
        if args.blocks < 1 or args.rounds_per_block < 1:
            print(f"throughput: error: --blocks and --rounds-per-block must be >= 1, got {args.blocks}, "
                  f"{args.rounds_per_block}", file=sys.stderr)
            return 2
        with contextlib.redirect_stdout(sys.stderr):
            costs = round_costs(args.workload, blocks=args.blocks, rounds_per_block=args.rounds_per_block,
                                batch_size=args.batch_size, seed=args.seed,
                                threads=args.threads or None, same_minibatch=args.same_minibatch)
        if _emit(costs, args):
            for name, a in costs["algos"].items():
                print(f"{costs['workload']} {name:20s} round {1e3 * a['round_s_median']:7.1f} ms  batch "
                      f"{1e3 * a['batch_s_median']:7.1f} ms  workload {a['workload_s']:7.1f} s  "
                      f"x{a['ratio_vs_maddpg']:.2f} of maddpg (rounds alone x{a['round_ratio_vs_maddpg']:.2f})")
        return 0
    try:
        with contextlib.redirect_stdout(sys.stderr):  # keep stdout for the result
            result = run_workload(args.workload, args.algo, frames=frames, batch_size=args.batch_size,
                                  buffer_size=args.buffer_size, seed=args.seed, alone_fraction=args.alone_fraction,
                                  warmup_frames=args.warmup_frames, threads=args.threads or None,
                                  adversary_update=args.adversary_update, share_params=args.share_params,
                                  other_actions=args.other_actions, alone_method=args.alone_method)
    except ValueError as err:
        print(f"throughput: error: {err}", file=sys.stderr)
        return 2
    result["argv"] = sys.argv[1:] if argv is None else argv
    if _emit(result, args):
        _print_human(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
