"""A hand-written reference policy for checking attacks on a policy that reacts to what it sees.

Trained toy-size runs often end with actions that barely depend on the observation, and no state
perturbation can hurt such a policy. :func:`write_go_to_landmark_run` writes a weights directory whose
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


def write_go_to_landmark_run(out_dir: str | Path, *, epsilon: float = 0.5, config=None) -> Path:
    """A weights directory (:func:`~torchrl_mgspa.training.checkpoint.save_weights`) of cn MADDPG
    networks whose actors are :func:`craft_go_to_landmark`; ``evaluate`` and ``load_run`` read it.

    Args:
        out_dir: the directory to write (``config.json`` and ``weights.pt``).
        epsilon: the run's perturbation budget, used when ``config`` is not given.
        config: the :class:`~torchrl_mgspa.training.TrainConfig` of the networks (scenario ``cn``,
            algo ``maddpg``); its seed draws the critics. Default: MADDPG on cn with ``epsilon``.
    """
    from torchrl_mgspa.evaluation.protocol import load_run
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.build import build_components
    from torchrl_mgspa.training.checkpoint import save_weights

    cfg = config if config is not None else TrainConfig(algo="maddpg", scenario="cn", epsilon=epsilon)
    if cfg.scenario != "cn" or cfg.algo != "maddpg":
        raise ValueError(f"the go-to-landmark policy is written for scenario 'cn' and algo 'maddpg' only; "
                         f"got scenario {cfg.scenario!r}, algo {cfg.algo!r}")
    # No training happens: a small buffer and one episode keep building the components cheap.
    cfg = cfg.replace(episodes=1, warmup_frames=10_000, batch_size=8, buffer_size=100)
    out = Path(out_dir)
    torch.manual_seed(cfg.seed)
    save_weights(build_components(cfg).loss, out, config=cfg, episodes_trained=0)
    # Crafted through the loaded run: its actors are the modules the loss's parameters drive.
    run = load_run(out)
    craft_go_to_landmark(run.parts.actors["agent"])
    save_weights(run.parts.loss, out, config=cfg, episodes_trained=0)
    return out
