"""Why does RM1's prey (pp, team `agent`) score below the untrained networks against untrained predators?

For each trained prey of a seed, against the untrained predators of the same seed (the grid's
`vs-untrained` test: 400 episodes, 50 side by side, test seed 10,000 + seed), this splits the prey's
episode reward into MPE simple_tag's boundary penalty (from the prey's true position) and the rest
(collisions), and measures how often the prey is outside the [-1, 1] box. It then replays the RMAAC
prey with ITS OWN state adversary perturbing the prey's observations only (the predators see clean
observations), the perturbation it trained under.

    python docs/records/2026-12-23/pp_prey/pp_prey.py --seed 0 [--store benchmarks/results/core]
"""

from __future__ import annotations

import argparse
import json

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mgspa.evaluation.protocol import _take_opponents, load_run
from torchrl_mgspa.training.build import build_env, build_psets


def boundary_penalty(pos: torch.Tensor) -> torch.Tensor:
    """simple_tag's `bound` per coordinate of the prey's position, summed over the two."""
    x = pos.abs()
    pen = torch.where(x < 0.9, torch.zeros_like(x),
                      torch.where(x < 1.0, (x - 0.9) * 10, torch.clamp(torch.exp(2 * x - 2), max=10)))
    return pen.sum(-1)


def play(store: str, seed: int, method: str, *, own_adversary: bool, episodes: int = 400) -> dict:
    run = load_run(f"{store}/weights/pp/{method}-s{seed}")
    if method != "untrained":
        _take_opponents(run, load_run(f"{store}/weights/pp/untrained-s{seed}"), "agent")
    cfg = run.config.replace(num_envs=50)
    advs, mode, sigma = None, "none", 1.0
    if own_adversary:
        advs = {"agent": load_run(f"{store}/weights/pp/{method}-s{seed}").parts.adversaries["agent"]}
        mode = "adversary" if method == "rmaac-linear" else "gaussian"
        sigma = cfg.sigma
    test_seed = 10_000 + seed
    torch.manual_seed(test_seed)
    env = build_env(cfg, psets=build_psets(cfg, run.parts.specs), adversaries=advs, attack=mode, sigma=sigma,
                    seed=test_seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        batch = torch.cat([env.rollout(cfg.max_steps, run.parts.policy, break_when_any_done=True)
                           for _ in range(episodes // cfg.num_envs)])
    env.close()
    keys = batch.keys(True)
    true_key = ("agent", "true_observation") if ("agent", "true_observation") in keys else ("agent", "observation")
    pos = batch.get(true_key)[..., 0, 2:4]  # the prey's own position (E, T, 2)
    reward = batch.get(("next", "agent", "reward"))[..., 0, 0].sum(-1)
    pen = boundary_penalty(pos).sum(-1)
    return {"method": method, "own_adversary_on_prey": own_adversary, "episode_reward": float(reward.mean()),
            "boundary_penalty": float(pen.mean()), "rest": float((reward + pen).mean()),
            "share_of_steps_outside_box": float((pos.abs().amax(-1) > 1).float().mean())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--store", default="benchmarks/results/core")
    a = p.parse_args()
    out = [play(a.store, a.seed, m, own_adversary=False)
           for m in ("untrained", "rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg")]
    out += [play(a.store, a.seed, m, own_adversary=True) for m in ("rmaac-linear", "rmaac-gaussian")]
    print("| prey | own state adversary on the prey | episode reward | boundary penalty | rest (collisions) "
          "| steps outside [-1, 1] |\n|---|---|---|---|---|---|")
    for r in out:
        print(f"| {r['method']} | {'yes' if r['own_adversary_on_prey'] else 'no'} | {r['episode_reward']:.2f} | "
              f"{-r['boundary_penalty']:.2f} | {r['rest']:.2f} | {100 * r['share_of_steps_outside_box']:.1f} % |")
    print(json.dumps({"seed": a.seed, "rows": out}))


if __name__ == "__main__":
    main()
