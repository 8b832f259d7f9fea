import sys, runpy, time, json
wt = sys.argv[1]; out = sys.argv[2]
sys.path.insert(0, wt + "/benchmarks")
from torchrl_mgspa.training import trainer as trmod
orig = trmod.Trainer._gradient_round
durs = []
def timed(self, batch):
    t0 = time.perf_counter(); r = orig(self, batch); durs.append(time.perf_counter() - t0); return r
trmod.Trainer._gradient_round = timed
sys.argv = [wt + "/benchmarks/throughput.py", "--workload", "W1", "--algo", "maddpg", "--share-params", "--other-actions", "policy",
            "--alone-fraction", "0", "--threads", "1", "--seed", "0", "--out", out]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit:
    pass
w = 100
print(wt, "n", len(durs), "per-100 means ms", [round(sum(durs[i:i+w]) / w * 1e3, 2) for i in range(0, len(durs), w)])
