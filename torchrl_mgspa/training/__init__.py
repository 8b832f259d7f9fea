"""Training: :class:`TrainConfig` and the loop behind ``mgspa train`` (:class:`Trainer`, :func:`train`)."""

from torchrl_mgspa.training.config import ALGOS, BACKENDS, NORMS, PERTURBATIONS, TrainConfig

__all__ = ["ALGOS", "BACKENDS", "NORMS", "PERTURBATIONS", "TrainConfig", "Trainer", "train", "build_components", "build_env"]


def __getattr__(name):
    # The loop imports torchrl and the env stack: defer it so that reading a config stays cheap.
    if name in ("Trainer", "train", "TrainingStopped", "NonFiniteError"):
        from torchrl_mgspa.training import trainer

        return getattr(trainer, name)
    if name in ("build_components", "build_env", "build_psets", "make_buffer", "Components"):
        from torchrl_mgspa.training import build

        return getattr(build, name)
    raise AttributeError(f"module 'torchrl_mgspa.training' has no attribute {name!r}")
