"""One cn M3DDPG training run with the paper's settings (one mpe2 env, openai/maddpg's schedule), shortened
to EPISODES, with the attacked point in closed form (``M3DDPGLoss(closed_form=True)``, the default) or by
the generic second critic pass (``closed_form=False``; the same values up to float rounding,
tests/test_losses_m3ddpg.py::test_closed_form_equals_the_generic_form).

    python closed_form_ab.py {closed,generic} EPISODES SEED OUT.json
"""
import json, os, sys, tempfile, time
from pathlib import Path

import torch

torch.set_num_threads(1)
from torchrl_mgspa.training.config import TrainConfig
from torchrl_mgspa.training.trainer import Trainer

variant, episodes, seed, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
if variant not in ("closed", "generic"):
    raise SystemExit("variant must be closed or generic")
cfg = TrainConfig(algo="m3ddpg", scenario="cn", episodes=episodes, seed=seed, save_buffer=False, checkpoint_every=0)
with tempfile.TemporaryDirectory() as tmp:
    tr = Trainer(cfg, Path(tmp) / "run")
    tr.parts.loss.closed_form = variant == "closed"
    t0 = time.perf_counter()
    summary = tr.run()
    wall = time.perf_counter() - t0
rec = {"variant": variant, "episodes": episodes, "seed": seed, "wall_s": wall, "load": os.getloadavg(),
       "closed_form": tr.parts.loss.closed_form, "recent_mean_reward": summary.get("recent_mean_reward"),
       "rounds": tr.rounds,
       "commit": os.popen(f"git -C {Path(__file__).resolve().parents[4]} rev-parse --short HEAD").read().strip()}
Path(out).write_text(json.dumps(rec, indent=1))
print(json.dumps(rec))
