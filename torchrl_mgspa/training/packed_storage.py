"""A replay storage that keeps each stored transition's entries side by side in memory."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase, is_tensor_collection
from tensordict.utils import unravel_key
from torchrl.data import LazyTensorStorage

__all__ = ["RowPackedTensorStorage"]


class RowPackedTensorStorage(LazyTensorStorage):
    """torchrl's :class:`~torchrl.data.LazyTensorStorage` with the entries of one transition in one row.

    LazyTensorStorage allocates every entry as its own ``(max_size, *shape)`` tensor, so sampling
    1024 random transitions gathers 1024 scattered rows from each of them: on CN eight tensors of a
    388 MB buffer, eight cache misses and, most of the time, eight TLB misses per transition. Here
    the entries of each dtype are the columns of ONE ``(max_size, width)`` tensor (bools as the
    columns of a ``uint8`` one), every entry a strided view of its columns with the shape and dtype
    LazyTensorStorage would give it, so one transition's entries of a dtype share a few cache
    lines and one page. Same preallocation (the full capacity at the first write), same bytes,
    same entries, same writes and reads (torchrl's own ``set`` / ``get`` index the views), so a
    buffer over it samples exactly what one over LazyTensorStorage samples
    (tests/test_packed_storage.py); ``state_dict`` / ``load_state_dict`` are LazyTensorStorage's.

    Only a single-dimensional tensordict storage is packed; anything else (tensors, pytrees,
    ``ndim > 1``, shared or consolidated storages) is initialised as LazyTensorStorage does.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=RowPackedTensorStorage(100), batch_size=4)
        >>> _ = rb.extend(TensorDict({"obs": torch.randn(10, 3, 5), "done": torch.zeros(10, 1, dtype=torch.bool)}, [10]))
        >>> rb.sample()["obs"].shape, rb.sample()["done"].dtype
        (torch.Size([4, 3, 5]), torch.bool)
        >>> rb.storage._storage["obs"].stride()   # obs is columns 0..14 of a (100, 15) float tensor
        (15, 5, 1)
    """

    def _init_standard(self, data: Any) -> None:
        if not is_tensor_collection(data) or self.ndim > 1 or self.consolidated:
            return super()._init_standard(data)
        if self.device == "auto":
            self.device = data.device
        data = data.to(self.device)
        if data.batch_dims:  # one transition, as TensorStorage.set hands it to _init
            return super()._init_standard(data)
        leaves = [(unravel_key(k), v) for k, v in data.items(include_nested=True, leaves_only=True)]
        if not leaves or any(not isinstance(v, torch.Tensor) for _, v in leaves):
            return super()._init_standard(data)
        views: dict[Any, torch.Tensor] = {}
        by_dtype: dict[torch.dtype, list] = {}
        for key, value in leaves:
            by_dtype.setdefault(value.dtype, []).append((key, value))
        for dtype, items in by_dtype.items():
            width = sum(v.numel() for _, v in items)
            packed = torch.empty(self.max_size, width, dtype=torch.uint8 if dtype is torch.bool else dtype,
                                 device=self.device)
            offset = 0
            for key, value in items:
                cols = packed[:, offset:offset + value.numel()]
                if dtype is torch.bool:
                    cols = cols.view(torch.bool)
                views[key] = cols.view(self.max_size, *value.shape)  # a view of the columns, never a copy
                offset += value.numel()
        # The storage tensordict has LazyTensorStorage's structure (nested batch sizes included)
        # with these views as its leaves.
        template: TensorDictBase = data.expand(self.max_size)
        self._storage = template.named_apply(lambda key, _: views[unravel_key(key)], nested_keys=True)
        self.initialized = True
