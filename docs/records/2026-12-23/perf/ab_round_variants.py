"""W1 at equal work: four variants of the gradient round in one process, one round each in shuffled order.

    PYTHONPATH=<worktree> python ab_round_variants.py maddpg <worktree>

base = the code as it is; rows = a shared network's plain forward over the (B, n, d) rows as they lie
(one linear per layer, identical rows evaluated once), not agent-major; nofrozen = the round without
``frozen_critic``. Minibatches from a 1e6 buffer holding 40 collector batches, as round_alone.py --big-buffer.
"""
import sys, tempfile, time
from pathlib import Path
wt = sys.argv[2] if len(sys.argv) > 2 else "."
sys.path.insert(0, wt + "/benchmarks")
import torch
torch.set_num_threads(1)
import torch.nn.functional as F
from throughput import MAX_STEPS, WORKLOADS, workload_config
from torchrl_mgspa.training.build import make_collector
from torchrl_mgspa.training.trainer import Trainer
import torchrl_mgspa.modules.actors as A
import contextlib
M = A.FusedMultiAgentMLP
orig_fwd = M.forward
def rows_fwd(self, *inputs):
    x = self._fused_input(inputs)
    if x is None or not self.share_params:
        return orig_fwd(self, *inputs)
    h = x[..., :1, :] if x.stride(-2) == 0 else x
    for kind, item in self._plan:
        h = item(h) if kind == "act" else F.linear(h, self.params.get((item, "weight")), self.params.get((item, "bias")))
    return h.expand(*x.shape[:-1], h.shape[-1])
from torchrl_mgspa.objectives.common import MultiGroupLoss
orig_fc = MultiGroupLoss.frozen_critic
@contextlib.contextmanager
def no_fc(self, batch):
    yield
VARIANTS = {"base": (orig_fwd, orig_fc), "rows": (rows_fwd, orig_fc), "nofrozen": (orig_fwd, no_fc), "rows+nofrozen": (rows_fwd, no_fc)}
def use(name):
    M.forward, MultiGroupLoss.frozen_critic = VARIANTS[name]
algo = sys.argv[1] if len(sys.argv) > 1 else "maddpg"
per_batch = WORKLOADS["W1"]["num_envs"] * MAX_STEPS
cfg = workload_config("W1", algo, frames=per_batch * 2, batch_size=1024, buffer_size=1_000_000, seed=0,
                      share_params=True, other_actions="policy")
tr = Trainer(cfg, Path(tempfile.mkdtemp()) / "x")
col = make_collector(tr.parts.env, tr.parts.policy, frames_per_batch=per_batch, device=cfg.device)
it = iter(col)
for _ in range(40):
    tr.buffer.extend(tr._stored(next(it).reshape(-1)))
col.shutdown()
samples = [tr.buffer.sample() for _ in range(30)]
for f in VARIANTS:
    use(f)
    for s in samples[:10]:
        tr._gradient_round(s)
res = {k: [] for k in VARIANTS}
names = list(VARIANTS)
import random
rng = random.Random(0)
for rep in range(150):
    order = names[:]; rng.shuffle(order)
    for name in order:
        use(name)
        s = samples[(rep * 4 + names.index(name)) % len(samples)]
        t0 = time.process_time()
        tr._gradient_round(s)
        res[name].append((time.process_time() - t0) * 1e3)
import statistics as st
for k, v in res.items():
    print(algo, k, "median ms %.3f  mean %.3f" % (st.median(v), st.mean(v)))
for k in names[1:]:
    r = [a / b for a, b in zip(res[k], res["base"])]
    print(k, "/ base: median of per-block ratios %.3f; ratio of medians %.3f" % (st.median(r), st.median(res[k]) / st.median(res["base"])))
