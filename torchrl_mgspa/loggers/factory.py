"""``get_logger``: torchrl's factory plus ``"mcap"`` (torchrl's ``get_logger`` is a closed if/elif chain)."""

from __future__ import annotations

from typing import Any

from torchrl.record.loggers.common import Logger

__all__ = ["get_logger", "LOGGER_TYPES"]

#: names accepted by :func:`get_logger` ("" / None give no logger, as in torchrl)
LOGGER_TYPES = ("mcap", "tensorboard", "csv", "wandb", "mlflow", "trackio")


def get_logger(logger_type: str | None, logger_name: str, experiment_name: str, **kwargs: Any) -> Logger | None:
    """A logger by name, with torchrl's signature.

    Args:
        logger_type: ``"mcap"`` (:class:`MCAPLogger`), or any name torchrl's
            ``torchrl.record.loggers.get_logger`` accepts (tensorboard, csv, wandb, mlflow, trackio);
            ``""``/``None`` return ``None``.
        logger_name: the log directory (torchrl's convention).
        experiment_name: the experiment name (the run directory under ``logger_name``).
        **kwargs: for ``"mcap"``, :class:`MCAPLogger`'s keyword options (a torchrl-style
            ``mcap_kwargs={...}`` dict is accepted too); otherwise passed to torchrl's ``get_logger``.
    """
    if logger_type == "mcap":
        from torchrl_mgspa.loggers.mcap_logger import MCAPLogger

        opts = dict(kwargs.pop("mcap_kwargs", {}))
        opts.update(kwargs)
        return MCAPLogger(exp_name=experiment_name, log_dir=logger_name, **opts)
    if logger_type in ("", None):
        return None
    if logger_type not in LOGGER_TYPES:
        raise ValueError(f"logger_type must be one of {LOGGER_TYPES} (or '' for none); got {logger_type!r}")
    from torchrl.record.loggers.utils import get_logger as torchrl_get_logger

    return torchrl_get_logger(logger_type, logger_name, experiment_name, **kwargs)
