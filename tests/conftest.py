"""Shared test set-up: one torch thread per test process (the suite runs under pytest-xdist on 2 cores),
and the helpers several test files use (import them with ``from conftest import ...``)."""

import os
import signal
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch


# A runner that starts the suite in the background (``cmd &`` in a non-interactive shell) leaves
# SIGINT ignored, and an ignored signal stays ignored in every child process, so the Ctrl-C tests'
# subprocesses would never see theirs. The suite restores Python's own handler, which children
# started from it then reset to the default on exec.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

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


# ---------------------------------------------------------------------------------------------------
# Comparing two DIFFERENT code paths (issue 19): a fused kernel against the module path, a vectorised
# env against the serial one, ... Their float32 results may differ in the last bits from one CPU to
# another (other SIMD kernels, other summation orders: ATEN_CPU_CAPABILITY=default reproduces that), so
# they are compared to a tolerance, not bit for bit. Bitwise equality (torch.equal) is kept for the
# same computation replayed: determinism, resume, a copy or a storage round trip.
#
# float32 rounds to 6e-8 relative per operation; the networks compared here (2 x 16-64 units, batches
# of 32) accumulate at most ~1e-6 relative between two summation orders. rtol 1e-5 leaves a 10x
# margin and is still 1e4-1e5 times smaller than what a real bug gives (a wrong sign, a missing term or
# a wrong row changes an entry by a sizeable fraction of its magnitude). The absolute part is 1e-6
# times the largest magnitude of the expected tensor, so an entry that cancels to near zero is judged
# against the size of the terms it is made of, and a tensor of small values keeps a small bound.
F32_RTOL = 1e-5
F32_ATOL = 1e-6


def assert_close_f32(actual, expected, *, rtol: float = F32_RTOL, atol: float = F32_ATOL, msg=None) -> None:
    """``actual`` equals ``expected`` to float32 rounding (see above); integer and boolean tensors exactly.
    Shapes and dtypes must agree."""
    assert actual.dtype == expected.dtype and actual.shape == expected.shape, (msg, actual.dtype, expected.dtype,
                                                                               actual.shape, expected.shape)
    if not (expected.is_floating_point() or expected.is_complex()):
        assert torch.equal(actual, expected), msg
        return
    scale = float(expected.detach().abs().max()) if expected.numel() else 0.0
    torch.testing.assert_close(actual, expected, rtol=rtol, atol=atol * max(scale, 1e-6), equal_nan=False,
                               msg=None if msg is None else lambda m: f"{msg}: {m}")


def assert_tensordicts_close(a, b, where=None) -> None:
    """The same keys, batch sizes, dtypes and shapes; every leaf equal as :func:`assert_close_f32` says."""
    assert set(a.keys(True, True)) == set(b.keys(True, True)), where
    assert a.batch_size == b.batch_size, where
    for key in a.keys(True, True):
        assert_close_f32(a.get(key), b.get(key), msg=(where, key) if where is not None else key)


def load_benchmark(name: str):
    """A script of benchmarks/ as a module (its helpers next to it importable), for tests that call
    its functions rather than its command line."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
