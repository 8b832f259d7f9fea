"""A num_envs=1 training run on the batch of one copy (the default since 70f0693) or on the bare
PettingZooWrapper (``--bare``, the path before), timed end to end.

usage: python one_env_run.py {batched,bare} ALGO EPISODES WARMUP_FRAMES OUT.json

With EPISODES=2000 and WARMUP_FRAMES=2600 a run makes 474 update rounds over 50,000 frames, about
the full protocol's 111 frames a round (250,000 frames, 2,245 rounds), in a fifth of its time.
"""
import json
import sys
import tempfile
import time

import torch

from torchrl_mgspa.envs import make_env
from torchrl_mgspa.training import TrainConfig, Trainer
from torchrl_mgspa.training import build as build_mod

mode, algo, episodes, warmup, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
if mode not in ("batched", "bare"):
    sys.exit("mode must be batched or bare")
torch.set_num_threads(1)
if mode == "bare":
    build_mod.make_env = lambda *a, **kw: make_env(*a, **{**kw, "batched": False})
cfg = TrainConfig(algo=algo, scenario="cn", episodes=episodes, warmup_frames=warmup, seed=0)
with tempfile.TemporaryDirectory() as d:
    trainer = Trainer(cfg, d)
    t0 = time.perf_counter()
    summary = trainer.run()
    wall = time.perf_counter() - t0
if summary.get("status") != "finished":  # stopped by a signal: no record of a partial run
    sys.exit(f"run ended with status {summary.get('status')!r}; nothing written")
rec = {"mode": mode, "algo": algo, "episodes": episodes, "warmup_frames": warmup, "wall_s": round(wall, 2),
       "update_rounds": summary["update_rounds"], "final_reward": summary["team_reward"]["final"],
       "env": type(trainer.parts.env.base_env).__name__, "start_utc": time.strftime("%H:%M:%S", time.gmtime(time.time() - wall))}
json.dump(rec, open(out, "w"), indent=1)
print(json.dumps(rec))
