"""One cn training run with the paper's settings (one mpe2 env, openai/maddpg's schedule), shortened to
EPISODES, with the package's direct collector policy or the TensorDictSequential of the same modules.

    python policy_ab.py {direct,sequential} ALGO EPISODES SEED OUT.json
"""
import json, os, resource, sys, tempfile, time
from pathlib import Path

import torch

torch.set_num_threads(1)
from tensordict.nn import TensorDictSequential

from torchrl_mgspa.training.config import TrainConfig
from torchrl_mgspa.training.trainer import Trainer

variant, algo, episodes, seed, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
cfg = TrainConfig(algo=algo, scenario="cn", episodes=episodes, seed=seed, save_buffer=False, checkpoint_every=0)
with tempfile.TemporaryDirectory() as tmp:
    tr = Trainer(cfg, Path(tmp) / "run")
    if variant == "sequential":
        p = tr.parts
        tr.parts.policy = TensorDictSequential(*[m for g in p.actors for m in (p.actors[g], p.exploration[g])])
    elif variant != "direct":
        raise SystemExit("variant must be direct or sequential")
    t0, c0 = time.perf_counter(), time.process_time()
    summary = tr.run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
rec = {"variant": variant, "algo": algo, "episodes": episodes, "seed": seed, "wall_s": wall, "cpu_s": cpu,
       "policy": type(tr.parts.policy).__name__, "load": os.getloadavg(),
       "recent_mean_reward": summary.get("recent_mean_reward"), "rounds": tr.rounds,
       "commit": os.popen(f"git -C {Path(__file__).resolve().parents[4]} rev-parse --short HEAD").read().strip()}
Path(out).write_text(json.dumps(rec, indent=1))
print(json.dumps(rec))
