"""``AliasedEntries``: a replay-buffer transform that stores an entry once when another is equal to it.

In a run without state perturbation (``StatePerturbation(attack="none")``: clean MADDPG and M3DDPG)
every ``(g, "true_observation")`` is a copy of ``(g, "observation")``, at s and at s', yet the
losses read both (the actors the perceived state, the critics the true one). Storing both doubles
the largest part of a transition (VMAS CN: 336 of 724 B) and the random reads of every sample.
This transform drops the copies when data enters the buffer (``inv``, which torchrl's replay buffer
calls in ``extend``, ``add`` and ``__setitem__``) after checking they ARE equal, and puts the source tensor back under the
copy's key in every sample (``forward``), so the losses see the layout of docs/design.md.

torchrl has transforms that rename, exclude or copy keys, but none that refuses to drop an entry
that is not a copy; the check is what makes dropping safe, so the transform is written here.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.transforms import Transform

__all__ = ["AliasedEntries"]


class AliasedEntries(Transform):
    """Stores each ``alias`` key of ``aliases`` (alias -> source) as its source only.

    Args:
        aliases: ``{alias key: source key}``; on ``extend`` every alias present must equal its
            source (else ``ValueError``) and is dropped; every sample gets ``alias = source`` (the
            same tensor, not a copy).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2,
        ...                             transform=AliasedEntries({"copy": "obs"}))
        >>> x = torch.randn(4, 3)
        >>> _ = rb.extend(TensorDict({"obs": x, "copy": x.clone()}, [4]))
        >>> sorted(rb.storage._storage.keys())
        ['obs']
        >>> s = rb.sample()
        >>> bool((s["copy"] == s["obs"]).all())
        True
    """

    def __init__(self, aliases: Mapping[NestedKey, NestedKey]) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if not aliases:
            raise ValueError("aliases must map at least one alias key to its source key")
        self.aliases = {unravel_key(a): unravel_key(s) for a, s in aliases.items()}
        for alias, source in self.aliases.items():
            if alias == source or alias in self.aliases.values():
                raise ValueError(f"aliases: {alias!r} cannot be both an alias and a source")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On sample: every alias is its source's tensor."""
        for alias, source in self.aliases.items():
            value = tensordict.get(source, None)
            if value is not None:
                tensordict.set(alias, value)
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On extend (torchrl's ``inv``, and ``Compose`` around it, call this): the data without its
        aliases, which must equal their sources."""
        present = []
        for alias, source in self.aliases.items():
            value = tensordict.get(alias, None)
            if value is None:
                continue
            src = tensordict.get(source, None)
            if src is None or src.shape != value.shape or not torch.equal(src, value):
                raise ValueError(
                    f"AliasedEntries: {alias!r} is not a copy of {source!r} in the data being stored; "
                    f"it can only be stored as an alias when the two are equal (no state perturbation)"
                )
            present.append(alias)
        return tensordict.exclude(*present) if present else tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.aliases})"
