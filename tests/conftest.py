"""Shared test set-up: one torch thread per test process (the suite runs under pytest-xdist on 2 cores),
and the helpers several test files use (import them with ``from conftest import ...``)."""

import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def toy(algo: str = "maddpg", **kw):
    """A TrainConfig small enough for tests: mpe2 CN, 8 episodes, checkpoints every 4."""
    from torchrl_mgspa.training import TrainConfig

    base = dict(algo=algo, scenario="cn", episodes=8, warmup_frames=50, batch_size=32, iterations=2,
                hidden=16, buffer_size=2000, checkpoint_every=4, frames_per_update=50)
    base.update(kw)
    return TrainConfig(**base)


def params(run_dir: Path) -> dict[str, torch.Tensor]:
    """The loss's parameters in a run's checkpoint."""
    from torchrl_mgspa.training.checkpoint import load_checkpoint

    return load_checkpoint(Path(run_dir) / "checkpoint.pt")["loss"]
