"""Cost of MCAP logging against a realistic per-episode training cost (target: < 2%).

It compares, per episode (against a stand-in for training, not the Trainer itself):

* logging: building the ``/train/episode`` record from a 25-step rollout tensordict of simple_spread
  (3 agents, obs 18, with true and perturbed observations) + ``log_episode`` (which FLUSHES: closes
  the chunk, compresses it with zstd and writes it) + one ``log_update`` with 8 loss/critic/grad/lr
  terms (flushed with the next episode);
* separately, for evaluation with trajectories on: one ``log_trajectory`` step (``/eval/trajectory``
  + ``/eval/scene``) built from simple_spread observations, per ENV STEP;
* training: one 25-step mpe2 simple_spread episode through torchrl's ``PettingZooWrapper`` with
  random actions (``env.rollout(25)``) + one Adam step of a 2x64 MLP (18 -> 5) on a batch of 1024.

Usage:
    python tools/perf/logging_overhead.py [--episodes 300] [--repeats 5] [--json OUT]

Timings are medians over ``--repeats`` runs, one torch thread.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time

import torch


def _median_time(fn, repeats: int, n: int) -> float:
    """Median over repeats of the mean seconds per call of ``fn`` called ``n`` times."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        out.append((time.perf_counter() - t0) / n)
    return statistics.median(out)


def bench_logging(episodes: int, repeats: int) -> dict:
    from tensordict import TensorDict

    from torchrl_mgspa.loggers import MCAPLogger, episode_record_from_tensordict, trajectory_record, update_record

    T, n, d = 25, 3, 18
    true = torch.randn(T, n, d)
    rollout = TensorDict({"agent": {"observation": true + 0.1 * torch.randn(T, n, d), "true_observation": true},
                          "next": {"agent": {"reward": torch.randn(T, n, 1)}}}, batch_size=[T])
    losses = {"loss_actor/agent": torch.tensor(0.3), "loss_qvalue/agent": torch.tensor(1.2),
              "loss_state_adversary/agent": torch.tensor(-0.3), "loss_critic_target": torch.tensor(0.9)}
    with tempfile.TemporaryDirectory() as tmp:
        lg = MCAPLogger("bench", tmp, handle_signals=False)
        lg.log_config({"algorithm": "rmaac", "scenario": "simple_spread_v3"})

        def episode_and_update(i):
            lg.log_update(update_record(update=i, frames=25 * i, losses=losses, critic_values={"agent": 1.0},
                                        grad_norms={"actor": 0.5, "critic": 2.0}, learning_rates={"actor": 1e-3}))
            lg.log_episode(episode_record_from_tensordict(rollout, episode=i, frames=25 * (i + 1), groups=["agent"]))

        def episode_only(i):
            lg.log_episode(episode_record_from_tensordict(rollout, episode=i, frames=25 * (i + 1), groups=["agent"]))

        def write_only(i, rec=episode_record_from_tensordict(rollout, episode=0, frames=25, groups=["agent"])):
            lg.log_episode(rec)

        names = ["agent_0", "agent_1", "agent_2"]
        step_obs = {a: true[0, i].numpy() for i, a in enumerate(names)}

        def trajectory_step(i):  # evaluation only (off in training): per env step, not per episode
            lg.log_trajectory(trajectory_record(episode=0, step=i, scenario="simple_spread_v3", agent_names=names,
                                                true_obs=step_obs, perceived_obs=step_obs))

        per_step_traj = _median_time(trajectory_step, repeats, episodes)
        per_ep_total = _median_time(episode_and_update, repeats, episodes)
        per_ep_record = _median_time(episode_only, repeats, episodes)
        per_ep_write = _median_time(write_only, repeats, episodes)
        lg.finish()
        size = lg.path.stat().st_size
        msgs = sum(lg.counts.values())
    return {"log_episode_plus_update_us": per_ep_total * 1e6, "log_episode_incl_record_build_us": per_ep_record * 1e6,
            "log_episode_write_and_flush_only_us": per_ep_write * 1e6, "bytes_per_message": size / msgs,
            "eval_trajectory_step_us": per_step_traj * 1e6}


def bench_training(episodes: int, repeats: int) -> dict:
    import importlib

    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.modules import MLP

    from torchrl_mgspa.envs.scenarios import SCENARIOS

    simple_spread = importlib.import_module(SCENARIOS["cn"].mpe2_module_path)  # the installed mpe2's version
    env = PettingZooWrapper(simple_spread.parallel_env(continuous_actions=True, max_cycles=25, N=3))
    env.set_seed(0)
    net = MLP(in_features=18, out_features=5, num_cells=[64, 64])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x, y = torch.randn(1024, 18), torch.randn(1024, 5)

    def rollout(_):
        env.rollout(25)

    def grad_step(_):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(x), y).backward()
        opt.step()

    r = _median_time(rollout, repeats, max(1, episodes // 10))
    g = _median_time(grad_step, repeats, max(1, episodes // 3))
    env.close()
    return {"rollout_25_steps_ms": r * 1e3, "grad_step_2x64_b1024_ms": g * 1e3, "training_per_episode_ms": (r + g) * 1e3}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", metavar="OUT")
    args = p.parse_args()
    torch.set_num_threads(1)
    log = bench_logging(args.episodes, args.repeats)
    train = bench_training(args.episodes, args.repeats)
    res = {
        **log,
        **train,
        "overhead_percent": 100 * log["log_episode_plus_update_us"] / 1e3 / train["training_per_episode_ms"],
        "target_percent": 2.0,
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread, "
                   f"Python {platform.python_version()}, torch {torch.__version__}",
    }
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
