"""``FlatSoftUpdate``: torchrl's :class:`~torchrl.objectives.SoftUpdate` in one fused kernel call."""

from __future__ import annotations

import torch
from torchrl.objectives import SoftUpdate

__all__ = ["FlatSoftUpdate"]


class FlatSoftUpdate(SoftUpdate):
    """:class:`~torchrl.objectives.SoftUpdate` with the same pairs and the same rule
    ``target ← (1 − τ)·target + τ·source``, applied by one ``torch._foreach_lerp_`` over flat lists.

    torchrl's ``step()`` walks its source/target tensordicts and calls ``lerp_`` per module through
    tensordict's nested apply; for networks as small as the paper's (2×64) that bookkeeping costs more
    than the arithmetic itself. The lists
    are the leaves of the very tensordicts torchrl built in ``init_()``, taken once: as with torchrl's
    own updater, moving the loss to another device afterwards needs a new updater.

    Args and keyword args: those of :class:`~torchrl.objectives.SoftUpdate` (``eps`` or ``tau``).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_mgspa.modules.actors import GroupSpec, make_actors
        >>> from torchrl_mgspa.modules.critics import make_critics
        >>> from torchrl_mgspa.objectives import FlatSoftUpdate, MADDPGLoss
        >>> specs = {"agent": GroupSpec(2, 4, Bounded(0.0, 1.0, (2, 5)))}
        >>> loss = MADDPGLoss(make_actors(specs), make_critics(specs, state_key="observation"))
        >>> updater = FlatSoftUpdate(loss, tau=0.01)
        >>> with torch.no_grad():
        ...     _ = loss.actor_network_params.apply(lambda p: p.add_(1.0))
        >>> updater.step()  # every target moved 1 % of the way: +0.01
    """

    _flat: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def _flat_pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        sources, targets = [], []
        for key, source in self._sources.items(True, True):
            key = key if isinstance(key, tuple) else (key,)
            target = self._targets[("target_" + key[0], *key[1:])]
            if target.requires_grad:
                raise RuntimeError("the target parameter is part of a graph.")
            sources.append(source.data)
            targets.append(target.data)
        return sources, targets

    def step(self) -> None:
        if not self.initialized:
            raise Exception(f"{type(self).__name__} must be initialized (`{type(self).__name__}.init_()`) "
                            f"before calling step()")
        if self._flat is None:
            self._flat = self._flat_pairs()
        sources, targets = self._flat
        with torch.no_grad():
            torch._foreach_lerp_(targets, sources, 1 - self.eps)
