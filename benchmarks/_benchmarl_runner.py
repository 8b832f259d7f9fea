"""Runs one BenchMARL MADDPG training on a CN workload and prints one JSON line.

This script is executed INSIDE BenchMARL's own virtual environment (BenchMARL 1.5.2 pins
torchrl 0.11, which cannot share an environment with torchrl_mgspa's torchrl 0.14), by
``benchmarks/peer_benchmarl.py``. It must not import torchrl_mgspa.

The configuration is issue 6's workload (W1/W2): VMAS simple_spread, 3 agents,
max_steps 25, 60 vectorised envs, 6000 frames per batch, batch 1024, 2x64 ReLU actor and
critic, lr 0.01, gamma 0.95, polyak tau 0.01, replay buffer 1e6. Every other option keeps
BenchMARL's own default (``base_experiment.yaml`` / ``maddpg.yaml``), recorded in the JSON.
Evaluation, rendering, checkpointing and all loggers are off, so only training is timed.

Only ``Experiment.run()`` is timed (``wall_s``); building the experiment (env, networks,
collector, 1e6 buffer) is reported separately as ``setup_s``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import sys
import tempfile
import time
import warnings

import benchmarl
import tensordict
import torch
import torchrl
import vmas
from benchmarl.algorithms import MaddpgConfig
from benchmarl.environments import VmasTask
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.experiment.callback import Callback
from benchmarl.models.mlp import MlpConfig

# frames per batch, gradient steps per batch, total frames; quick sizes keep the W1/W2
# ratio of gradient steps to frames (1 per 100 / 1 per 5).
WORKLOADS = {
    "W1": {"frames_per_batch": 6000, "n_optimizer_steps": 60, "frames": 120_000},
    "W2": {"frames_per_batch": 6000, "n_optimizer_steps": 1200, "frames": 60_000},
}
QUICK = {
    "W1": {"frames_per_batch": 6000, "n_optimizer_steps": 60, "frames": 12_000},
    "W2": {"frames_per_batch": 3000, "n_optimizer_steps": 600, "frames": 3_000},
}
N_ENVS = 60
MAX_STEPS = 25
N_AGENTS = 3


class _PerBatch(Callback):
    # Experiment.mean_return is set by BenchMARL's logger (mean over the episodes that ended in
    # the batch just collected) before on_batch_collected is called.
    def __init__(self):
        super().__init__()
        self.returns: list[float] = []

    def on_batch_collected(self, batch):
        self.returns.append(float(self.experiment.mean_return))


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workload", required=True, choices=sorted(WORKLOADS))
    parser.add_argument("--quick", action="store_true", help="toy-size run for smoke tests")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    sizes = (QUICK if args.quick else WORKLOADS)[args.workload]

    save_dir = tempfile.TemporaryDirectory(prefix="benchmarl_peer_")

    config = ExperimentConfig.get_from_yaml()
    config.sampling_device = "cpu"
    config.train_device = "cpu"
    config.buffer_device = "cpu"
    config.gamma = 0.95
    config.lr = 0.01
    config.polyak_tau = 0.01
    config.soft_target_update = True
    config.max_n_iters = None
    config.max_n_frames = sizes["frames"]
    config.off_policy_collected_frames_per_batch = sizes["frames_per_batch"]
    config.off_policy_n_envs_per_worker = N_ENVS
    config.off_policy_n_optimizer_steps = sizes["n_optimizer_steps"]
    config.off_policy_train_batch_size = 1024
    config.off_policy_memory_size = 1_000_000
    config.off_policy_init_random_frames = 0
    config.off_policy_use_prioritized_replay_buffer = False
    config.evaluation = False
    config.render = False
    config.evaluation_interval = sizes["frames_per_batch"]  # unused: evaluation is off
    config.loggers = []
    config.create_json = False
    config.save_folder = save_dir.name
    config.checkpoint_interval = 0
    config.checkpoint_at_end = False

    task = VmasTask.SIMPLE_SPREAD.get_task()
    task.config.update({"max_steps": MAX_STEPS, "n_agents": N_AGENTS})

    algorithm_config = MaddpgConfig.get_from_yaml()
    model_config = MlpConfig(
        num_cells=[64, 64], layer_class=torch.nn.Linear, activation_class=torch.nn.ReLU
    )
    critic_model_config = MlpConfig(
        num_cells=[64, 64], layer_class=torch.nn.Linear, activation_class=torch.nn.ReLU
    )

    per_batch = _PerBatch()
    # torchrl's logger holds its own handle on stdout (redirect_stdout cannot reach it).
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    # BenchMARL and tqdm write progress to stdout/stderr; keep stdout for the one JSON line.
    with contextlib.redirect_stdout(sys.stderr), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        experiment = Experiment(
            task=task,
            algorithm_config=algorithm_config,
            model_config=model_config,
            critic_model_config=critic_model_config,
            seed=args.seed,
            config=config,
            callbacks=[per_batch],
        )
        t1 = time.perf_counter()
        experiment.run()
        t2 = time.perf_counter()
    save_dir.cleanup()

    frames = int(experiment.total_frames)
    wall = t2 - t1

    def _finite(x):
        return x if math.isfinite(x) else None

    result = {
        "peer": "benchmarl",
        "version": benchmarl.__version__,
        "workload": args.workload,
        "quick": bool(args.quick),
        "frames": frames,
        "wall_s": wall,
        "frames_per_s": frames / wall,
        "setup_s": t1 - t0,
        "final_mean_episode_reward": _finite(per_batch.returns[-1]) if per_batch.returns else None,
        "first_mean_episode_reward": _finite(per_batch.returns[0]) if per_batch.returns else None,
        "mean_episode_reward_per_batch": [_finite(r) for r in per_batch.returns],
        "gradient_steps": experiment.n_iters_performed * sizes["n_optimizer_steps"],
        "iterations": experiment.n_iters_performed,
        "torch_threads": torch.get_num_threads(),
        "seed": args.seed,
        "versions": {
            "benchmarl": benchmarl.__version__,
            "torch": torch.__version__,
            "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__,
            "vmas": vmas.__version__,
            "python": sys.version.split()[0],
        },
        "config": {
            "task": "vmas/simple_spread",
            "task_config": dict(task.config),
            "n_envs": N_ENVS,
            **sizes,
            "train_batch_size": config.off_policy_train_batch_size,
            "memory_size": config.off_policy_memory_size,
            "lr": config.lr,
            "gamma": config.gamma,
            "polyak_tau": config.polyak_tau,
            "clip_grad_norm": config.clip_grad_norm,
            "clip_grad_val": config.clip_grad_val,
            "adam_eps": config.adam_eps,
            "exploration_eps_init": config.exploration_eps_init,
            "exploration_eps_end": config.exploration_eps_end,
            "share_policy_params": config.share_policy_params,
            "algorithm": {k: v for k, v in vars(algorithm_config).items()},
            "model": {"num_cells": [64, 64], "activation": "ReLU"},
        },
    }
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
