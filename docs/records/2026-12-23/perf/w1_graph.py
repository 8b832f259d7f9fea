import sys, tempfile, collections
from pathlib import Path
wt = sys.argv[1]
sys.path.insert(0, wt + "/benchmarks")
import torch
torch.set_num_threads(1)
from throughput import MAX_STEPS, WORKLOADS, workload_config
from torchrl_mgspa.training.build import make_collector
from torchrl_mgspa.training.trainer import Trainer
per_batch = WORKLOADS["W1"]["num_envs"] * MAX_STEPS
cfg = workload_config("W1", "maddpg", frames=per_batch * 2, batch_size=1024, buffer_size=100000, seed=0, share_params=True, other_actions="policy")
tr = Trainer(cfg, Path(tempfile.mkdtemp()) / "x")
col = make_collector(tr.parts.env, tr.parts.policy, frames_per_batch=per_batch, device=cfg.device)
tr.buffer.extend(tr._stored(next(iter(col)).reshape(-1))); col.shutdown()
b = tr.buffer.sample()
L = tr.parts.loss
def nodes(t):
    seen, st, c = set(), [t.grad_fn], collections.Counter()
    while st:
        f = st.pop()
        if f is None or f in seen: continue
        seen.add(f); c[type(f).__name__] += 1
        st += [n for n, _ in f.next_functions]
    return c
v, _ = L.loss_value(b)
cv = nodes(v)
ctx = L.frozen_critic(b) if hasattr(L, "frozen_critic") else None
if ctx is not None: ctx.__enter__()
a, _ = L.loss_actor(b)
ca = nodes(a)
print(wt, "loss_value nodes", sum(cv.values()), dict(cv.most_common()))
print(wt, "loss_actor nodes", sum(ca.values()), dict(ca.most_common()))
