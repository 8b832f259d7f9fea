import sys, tempfile, time
from pathlib import Path
wt = sys.argv[1]
sys.path.insert(0, wt + "/benchmarks")
import torch
torch.set_num_threads(1)
from throughput import workload_config, WORKLOADS, MAX_STEPS
from torchrl_mgspa.training.build import make_collector
from torchrl_mgspa.training.trainer import Trainer
from torch.profiler import profile, ProfilerActivity
w = WORKLOADS["W1"]; per_batch = w["num_envs"] * MAX_STEPS
tmp = tempfile.mkdtemp()
cfg = workload_config("W1", "maddpg", frames=per_batch * 2, batch_size=1024, buffer_size=1_000_000, seed=0, share_params=True, other_actions="policy")
tr = Trainer(cfg, Path(tmp) / "x")
col = make_collector(tr.parts.env, tr.parts.policy, frames_per_batch=per_batch, device=cfg.device)
it = iter(col)
for _ in range(40): tr.buffer.extend(tr._stored(next(it).reshape(-1)))
col.shutdown()
samples = [tr.buffer.sample() for _ in range(30)]
for s in samples[:10]: tr._gradient_round(s)
ts = []
for rep in range(5):
    t0 = time.perf_counter()
    for s in samples: tr._gradient_round(s)
    ts.append((time.perf_counter() - t0) / len(samples) * 1e3)
print(wt, "round ms", sorted(ts))
loss = tr.parts.loss
def tm(fn):
    r = []
    for rep in range(5):
        t0 = time.perf_counter()
        for s in samples: fn(s)
        r.append((time.perf_counter() - t0) / len(samples) * 1e3)
    return round(min(r), 3)
def v(s):
    x, _ = loss.loss_value(s); x.backward()
def a(s):
    with loss.frozen_critic(s):
        x, _ = loss.loss_actor(s); x.backward()







