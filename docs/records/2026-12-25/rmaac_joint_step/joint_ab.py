"""One cn RMAAC training run with the paper's settings (one mpe2 env, openai/maddpg's schedule, the
simultaneous actor and state-adversary update), shortened to EPISODES, with the package's one-pass
``RMAACLoss.loss_actor_and_adversary`` ("joint") or the plain two-pass form of the same update ("two-pass"):
``loss_actor`` and ``loss_adversary`` evaluated separately at the same parameters and back-propagated
together (``loss_actor`` reads b without ω's graph, ``loss_adversary`` reads the actors' parameters
detached, so θ gets ∂loss_actor/∂θ and ω ∂loss_adversary/∂ω, the one-pass form's gradients up to float
rounding), then the same clipped optimiser steps.

    python joint_ab.py {joint,two-pass} EPISODES SEED OUT.json
"""
import json, os, sys, tempfile, time
from pathlib import Path

import torch

torch.set_num_threads(1)
from torchrl_mgspa.training.config import TrainConfig
from torchrl_mgspa.training.trainer import Trainer

variant, episodes, seed, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cfg = TrainConfig(algo="rmaac", scenario="cn", episodes=episodes, seed=seed, save_buffer=False, checkpoint_every=0)
with tempfile.TemporaryDirectory() as tmp:
    tr = Trainer(cfg, Path(tmp) / "run")
    loss = tr.parts.loss
    if variant == "two-pass":
        def two_pass(batch, *, diagnostics=True):
            actor, _ = loss.loss_actor(batch)
            adversary, _ = loss.loss_adversary(batch, diagnostics=diagnostics)
            return actor + adversary, {"loss_adversary": adversary.detach()}

        loss.loss_actor_and_adversary = two_pass
    elif variant != "joint":
        raise SystemExit("variant must be joint or two-pass")
    t0 = time.perf_counter()
    summary = tr.run()
    wall = time.perf_counter() - t0
rec = {"variant": variant, "episodes": episodes, "seed": seed, "wall_s": wall, "load": os.getloadavg(),
       "adversary_update": cfg.adversary_update, "recent_mean_reward": summary.get("recent_mean_reward"),
       "rounds": tr.rounds,
       "commit": os.popen(f"git -C {Path(__file__).resolve().parents[4]} rev-parse --short HEAD").read().strip()}
Path(out).write_text(json.dumps(rec, indent=1))
print(json.dumps(rec))
