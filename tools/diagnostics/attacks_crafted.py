"""The worst-case attacks against a crafted, known-good policy (cooperative navigation).

    python tools/diagnostics/attacks_crafted.py --out /tmp/crafted --episodes 50 --br-episodes 300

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--br-episodes", type=int, default=300)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from torchrl_mgspa.evaluation import evaluate
    from torchrl_mgspa.evaluation.reference import write_go_to_landmark_run

    run_dir = write_go_to_landmark_run(Path(args.out) / "crafted", epsilon=0.5)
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
