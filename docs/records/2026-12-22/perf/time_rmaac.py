"""cProfile of W3 RMAAC update rounds. usage: PYTHONPATH=<wt> prof_rmaac.py <wt> <out.txt>"""
import cProfile, pstats, sys, tempfile, time
from pathlib import Path
import torch
sys.path.insert(0, sys.argv[1] + "/benchmarks")
import throughput as tp
from torchrl_mgspa.training.build import make_collector
from torchrl_mgspa.training.trainer import Trainer
torch.set_num_threads(1)
cfg = tp.workload_config("W3", "rmaac", frames=1000, batch_size=1024, buffer_size=4096, seed=0, warmup_frames=0)
tr = Trainer(cfg, Path(tempfile.mkdtemp()) / "r")
p = tr.parts
col = make_collector(p.env, p.policy, frames_per_batch=1000, device=cfg.device)
tr.buffer.extend(tr._stored(next(iter(col)).reshape(-1)))
batches = [tr.buffer.sample() for _ in range(4)]
for b in batches: tr._gradient_round(b)
ts = []
for r in range(24):
    t0 = time.perf_counter(); tr._gradient_round(batches[r % 4]); ts.append(time.perf_counter() - t0)
ts.sort(); print("round ms median", ts[12] * 1e3, "min", ts[0] * 1e3)
if len(sys.argv) > 3: sys.exit(0)
pr = cProfile.Profile(); pr.enable()
for r in range(8): tr._gradient_round(batches[r % 4])
pr.disable()
with open(sys.argv[2], "w") as f:
    pstats.Stats(pr, stream=f).sort_stats("tottime").print_stats(35)
    pstats.Stats(pr, stream=f).sort_stats("cumulative").print_stats(45)
col.shutdown()
