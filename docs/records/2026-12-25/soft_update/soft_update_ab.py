"""W2 MADDPG full runs, FlatSoftUpdate (the package's) against torchrl's SoftUpdate, alternated."""
import json, os, sys, tempfile, time
from pathlib import Path
import torch
torch.set_num_threads(1)
sys.path.insert(0, str(Path(__file__).resolve().parents[4] / "benchmarks"))
from throughput import workload_config
from torchrl.objectives import SoftUpdate
from torchrl_mgspa.training.trainer import Trainer

workload, algo, pairs = sys.argv[1], sys.argv[2], int(sys.argv[3])
out = []
for i in range(pairs):
    for variant in (("flat", "plain") if i % 2 == 0 else ("plain", "flat")):
        cfg = workload_config(workload, algo)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            tr = Trainer(cfg, Path(tmp) / "run")
            if variant == "plain":
                tr.parts.updater = SoftUpdate(tr.parts.loss, tau=cfg.tau)
            t1 = time.perf_counter()
            summary = tr.run()
            wall = time.perf_counter() - t1
        rec = {"pair": i, "variant": variant, "wall_s": wall, "setup_s": t1 - t0, "load": os.getloadavg(),
               "final": {k: v for k, v in (summary or {}).items() if "reward" in k} if isinstance(summary, dict) else str(summary)[:200]}
        out.append(rec); print(json.dumps(rec), flush=True)
json.dump({"workload": workload, "algo": algo, "runs": out, "commit": os.popen(f"git -C {Path(__file__).resolve().parents[4]} rev-parse --short HEAD").read().strip()},
          open(Path(sys.argv[4]) if len(sys.argv) > 4 else Path(f"su_{workload}_{algo}.json"), "w"), indent=1)
