"""Copy the root done flags into every agent group, so losses read ``(group, "done")`` on any backend."""

from __future__ import annotations

from typing import Mapping, Sequence

from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

__all__ = ["GroupDone"]


class GroupDone(Transform):
    """Expand the root ``done``/``terminated``/``truncated`` flags to each group's shape ``(*B, n, 1)``.

    VMAS reports these flags at the root only (shape ``(*B, 1)``) while mpe2 through PettingZoo also
    reports them per group. torchrl's :class:`~torchrl.envs.transforms.ExpandAs` writes an expanded
    done into the *observation* spec when the output key differs from the input key, which would
    hide ``(group, "done")`` from ``env.done_keys``; this transform writes it into the done spec, like
    the PettingZoo wrapper does, and does it at reset as well.

    Args:
        group_sizes: group name -> number of agents in the group.
        done_keys: the root flags to copy (those present in the parent's done spec are used).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.libs.vmas import VmasEnv
        >>> base = VmasEnv("simple_spread", num_envs=2, continuous_actions=True)
        >>> env = TransformedEnv(base, GroupDone({"agent": 3}))
        >>> env.reset()["agent", "done"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(
        self,
        group_sizes: Mapping[str, int],
        done_keys: Sequence[str] = ("done", "terminated", "truncated"),
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if not group_sizes:
            raise ValueError("group_sizes must name at least one group")
        for group, n in group_sizes.items():
            if not isinstance(n, int) or n < 1:
                raise ValueError(f"group_sizes[{group!r}] must be a positive integer, got {n!r}")
        self.group_sizes = dict(group_sizes)
        self.done_keys = tuple(done_keys)

    def _expand(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.done_keys:
            flag = tensordict.get(key, None)
            if flag is None:
                continue
            for group, n in self.group_sizes.items():
                # clone: an expanded view would share memory across agents in replay buffers
                value = flag.unsqueeze(-2).expand(*flag.shape[:-1], n, flag.shape[-1]).clone()
                tensordict.set((group, key), value)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._expand(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Offline use (e.g. on collected data): expand the flags under "next".
        nxt = tensordict.get("next", None)
        if nxt is not None:
            self._expand(nxt)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._expand(tensordict_reset)

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        done_spec = output_spec["full_done_spec"]
        batch = done_spec.shape
        for group, n in self.group_sizes.items():
            if group in done_spec.keys():
                group_spec = done_spec[group]
            else:
                group_spec = Composite(shape=(*batch, n), device=done_spec.device)
            for key in self.done_keys:
                if key not in done_spec.keys():
                    continue
                root = done_spec[key]
                group_spec[key] = root.unsqueeze(-2).expand(*batch, n, *root.shape[len(batch):])
            done_spec[group] = group_spec
        output_spec["full_done_spec"] = done_spec
        return output_spec
