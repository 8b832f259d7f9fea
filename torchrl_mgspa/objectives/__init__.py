"""TorchRL loss modules of the paper's algorithms: RMAAC and the baselines MADDPG and M3DDPG.

All three share the per-group machinery of :mod:`torchrl_mgspa.objectives.common`: centralised
critics over every group, functional target networks for :class:`~torchrl.objectives.SoftUpdate`,
one TD(0) estimator per group.
"""

from __future__ import annotations

from torchrl_mgspa.objectives.m3ddpg import M3DDPGLoss
from torchrl_mgspa.objectives.maddpg import MADDPGLoss
from torchrl_mgspa.objectives.rmaac import RMAACLoss
from torchrl_mgspa.objectives.soft_update import FlatSoftUpdate

__all__ = ["FlatSoftUpdate", "M3DDPGLoss", "MADDPGLoss", "RMAACLoss"]
