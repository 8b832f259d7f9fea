"""The worst-case attacks against a crafted, known-good policy (cooperative navigation).

    python benchmarks/attacks_crafted.py --out /tmp/crafted --episodes 50 --br-episodes 300

Agent i of simple_spread moves towards landmark i (its action is a monotone function of the
landmark's relative position in its observation), written into a real run's actor weights (as in
tests/test_attacks.py). Unlike our briefly trained runs, this policy reacts to what it sees, so it
shows what the attacks do: clean vs random N(0,1), uniform f4 and the MAD, critic and best-response
attacks within ε = 0.5 (L∞). The critic attack uses the run's untrained critic (it is a check of
the machinery, not of a meaningful value function). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def craft_go_to_landmark(actor, n_agents: int = 3, gain: float = 6.0) -> None:
    import torch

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
            for hidden, act in ((0, 2), (1, 1), (2, 4), (3, 3)):
                w2[i, act, hidden] = gain
            b2[i] = -3.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--br-episodes", type=int, default=300)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from torchrl_mgspa.evaluation import evaluate, load_run
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.trainer import Trainer

    run_dir = Path(args.out) / "crafted"
    cfg = TrainConfig(algo="maddpg", scenario="cn", episodes=1, warmup_frames=10_000, batch_size=8, buffer_size=100,
                      save_buffer=False, checkpoint_every=0, epsilon=0.5)
    Trainer(cfg, run_dir).run()
    run = load_run(run_dir)
    craft_go_to_landmark(run.parts.actors["agent"])
    ckpt = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    ckpt["loss"] = run.parts.loss.state_dict()
    torch.save(ckpt, run_dir / "checkpoint.pt")
    out = {"episodes": args.episodes, "epsilon": 0.5, "norm": "linf"}
    br_opts = {"max_episodes": args.br_episodes, "episodes_per_round": 10, "updates_per_round": 25,
               "batch_size": 256, "min_rounds": 10, "window": 5, "tol": 0.02}
    for attack, opts in (("none", None), ("random", None), ("uniform", None), ("mad", None), ("critic", None),
                         ("best-response", br_opts)):
        t0 = time.monotonic()
        res = evaluate(run_dir, attack=attack, episodes=args.episodes, seed=7, attack_options=opts)
        out[attack] = {"mean": round(res["teams"]["agent"]["mean_reward"], 3),
                       "var": round(res["teams"]["agent"]["var_reward"], 3), "wall_s": round(time.monotonic() - t0, 1)}
        if "best_response" in res:
            br = res["best_response"]
            out[attack].update(br_episodes=br["episodes"], br_rounds=br["rounds"], br_stopped=br["stopped"],
                               br_first_rounds=[round(x, 2) for x in br["adversary_returns"][:3]],
                               br_last_rounds=[round(x, 2) for x in br["adversary_returns"][-3:]])
    print(json.dumps(out))


if __name__ == "__main__":
    main()
