"""Times ``Trainer._gradient_round`` alone at W1's equal-work configuration (BenchMARL's: shared
networks, every agent's current action in the critic), on 30 replay minibatches.

    PYTHONPATH=<worktree> python round_alone.py <worktree> [--big-buffer] [--profile]

Default: the minibatches come from a small buffer holding one collector batch. ``--big-buffer``:
from a 1e6 buffer holding 40 collector batches (60k transitions), as in a full run.
``--profile``: then the per-shape operator profile of ten rounds (round_big_buffer_profile.txt
is ``--big-buffer --profile`` on 500204a and on the current code).
"""
import sys
import tempfile
import time
from pathlib import Path

wt = sys.argv[1]
big, prof = "--big-buffer" in sys.argv, "--profile" in sys.argv
sys.path.insert(0, wt + "/benchmarks")
import torch  # noqa: E402

torch.set_num_threads(1)
from throughput import MAX_STEPS, WORKLOADS, workload_config  # noqa: E402
from torchrl_mgspa.training.build import make_collector  # noqa: E402
from torchrl_mgspa.training.trainer import Trainer  # noqa: E402

per_batch = WORKLOADS["W1"]["num_envs"] * MAX_STEPS
cfg = workload_config("W1", "maddpg", frames=per_batch * 2, batch_size=1024,
                      buffer_size=1_000_000 if big else 4 * per_batch, seed=0,
                      share_params=True, other_actions="policy")
tr = Trainer(cfg, Path(tempfile.mkdtemp()) / "x")
col = make_collector(tr.parts.env, tr.parts.policy, frames_per_batch=per_batch, device=cfg.device)
it = iter(col)
for _ in range(40 if big else 1):
    tr.buffer.extend(tr._stored(next(it).reshape(-1)))
col.shutdown()
samples = [tr.buffer.sample() for _ in range(30)]
for s in samples[:10]:
    tr._gradient_round(s)
ts = []
for _ in range(5):
    t0 = time.perf_counter()
    for s in samples:
        tr._gradient_round(s)
    ts.append((time.perf_counter() - t0) / len(samples) * 1e3)
print(wt, "round ms", sorted(ts))
if prof:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as p:
        for s in samples[:10]:
            tr._gradient_round(s)
    rows = sorted(((e.key, str(e.input_shapes)[:70], e.count / 10, e.self_cpu_time_total / 10)
                   for e in p.key_averages(group_by_input_shape=True)), key=lambda r: -r[3])
    print("self total per round us", round(sum(r[3] for r in rows)))
    for r in rows[:30]:
        print(f"  {r[0][:28]:28s} {r[1]:70s} x{r[2]:5.1f} {r[3]:7.0f}us")
