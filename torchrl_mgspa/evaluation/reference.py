"""A hand-written reference policy for checking attacks on a policy that reacts to what it sees.

Trained toy-size runs often end with actions that barely depend on the observation, and no state
perturbation can hurt such a policy. :func:`write_go_to_landmark_run` writes a run directory whose
MADDPG actors are set by hand to "agent i moves towards landmark i" on simple_spread (cn), so the
attacks of :mod:`torchrl_mgspa.evaluation.attacks` can be shown to bite (tests and
tools/diagnostics/attacks_crafted.py use it).
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["craft_go_to_landmark", "write_go_to_landmark_run"]


def craft_go_to_landmark(actor, n_agents: int = 3, gain: float = 6.0) -> None:
    """Sets a cn actor (per-agent 2×H MLP + tanh into [0, 1]^5) to steer agent i to landmark i.

    simple_spread observation: vel(2) pos(2) landmark_rel(3×2) others(2×2) comm(4); action
    [none, −x, +x, −y, +y].
    """
    params = dict(actor.named_parameters())
    w0, b0 = params["module.0.module.params.0.weight"], params["module.0.module.params.0.bias"]
    w1, b1 = params["module.0.module.params.2.weight"], params["module.0.module.params.2.bias"]
    w2, b2 = params["module.0.module.params.4.weight"], params["module.0.module.params.4.bias"]
    with torch.no_grad():
        for t in (w0, b0, w1, b1, w2, b2):
            t.zero_()
        for i in range(n_agents):
            dx, dy = 4 + 2 * i, 5 + 2 * i
            w0[i, 0, dx], w0[i, 1, dx], w0[i, 2, dy], w0[i, 3, dy] = 1.0, -1.0, 1.0, -1.0
            for k in range(4):
                w1[i, k, k] = 1.0
            # hidden 0: dx>0 -> +x (2); 1: dx<0 -> -x (1); 2: dy>0 -> +y (4); 3: dy<0 -> -y (3)
            for hidden, act in ((0, 2), (1, 1), (2, 4), (3, 3)):
                w2[i, act, hidden] = gain
            b2[i] = -3.0  # tanh(-3): about zero force when the landmark is reached


def write_go_to_landmark_run(run_dir: str | Path, *, epsilon: float = 0.5) -> Path:
    """A one-episode MADDPG run on cn (no update) whose checkpointed actors are :func:`craft_go_to_landmark`."""
    from torchrl_mgspa.evaluation.protocol import load_run
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.checkpoint import load_checkpoint, write_checkpoint
    from torchrl_mgspa.training.trainer import Trainer

    run_dir = Path(run_dir)
    cfg = TrainConfig(algo="maddpg", scenario="cn", episodes=1, warmup_frames=10_000, batch_size=8,
                      buffer_size=100, save_buffer=False, checkpoint_every=0, epsilon=epsilon)
    Trainer(cfg, run_dir).run()
    run = load_run(run_dir)
    craft_go_to_landmark(run.parts.actors["agent"])
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    ckpt["loss"] = run.parts.loss.state_dict()
    write_checkpoint(ckpt, run_dir / "checkpoint.pt")
    return run_dir
