"""Train one algorithm on cn (mpe2, 4 envs, the paper's round: batch 1024, 20 iterations, one round per
100 frames after a 2,000-frame warm-up, seed 0) for EPISODES episodes, then save the loss's state dict
to OUT.pt. Run it with the OLD and the NEW worktree on PYTHONPATH (and NEW again under
ATEN_CPU_CAPABILITY=default, other kernels: the same code rounding differently), then compare the
outputs with divergence_compare.py.

    PYTHONPATH=<worktree> python divergence_run.py ALGO EPISODES OUT
"""
import sys

import torch

from torchrl_mgspa.training import TrainConfig
from torchrl_mgspa.training.trainer import Trainer

algo, episodes, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
torch.set_num_threads(1)
cfg = TrainConfig(algo=algo, scenario="cn", backend="mpe2", num_envs=4, episodes=episodes, warmup_frames=2000,
                  batch_size=1024, iterations=20, frames_per_update=100, checkpoint_every=0, save_buffer=False, seed=0)
trainer = Trainer(cfg, out + "_run", progress=False)
trainer.run()
torch.save({k: v.detach().clone() for k, v in trainer.parts.loss.state_dict().items() if torch.is_tensor(v)}, out + ".pt")
