"""Random transition batches in the package's tensordict layout (docs/design.md), for examples and tests."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict

from torchrl_mgspa.modules.actors import GroupSpec, group_specs

__all__ = ["random_batch"]


def random_batch(
    specs: Mapping[str, GroupSpec],
    batch_size: int,
    *,
    epsilon: float = 0.1,
    dtype: torch.dtype = torch.float32,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """A replay-buffer-like batch of ``batch_size`` transitions with every key the losses read.

    Per group: ``observation`` (= ``true_observation`` + ``perturbation``), ``true_observation``,
    ``perturbation`` (uniform in [−ε, ε]), ``action`` (uniform in the action box), and under
    ``"next"`` the same observations plus ``reward`` and all-False ``done``/``terminated``/``truncated``.

    Args:
        specs: ``dict[group, GroupSpec]``.
        batch_size: number of transitions.

    Keyword Args:
        epsilon: half-width of the random perturbations.
        dtype: floating dtype of the float entries (flags stay boolean).
        generator: optional torch generator.

    Returns:
        a TensorDict of batch size ``[batch_size]``.
    """
    specs = group_specs(specs)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    B = batch_size

    def randn(*shape):
        return torch.randn(*shape, generator=generator, dtype=dtype)

    def rand(*shape):
        return torch.rand(*shape, generator=generator, dtype=dtype)

    root, nxt = {}, {}
    for g, s in specs.items():
        n, d = s.n_agents, s.obs_dim
        low, high = s.action_spec.space.low.to(dtype), s.action_spec.space.high.to(dtype)
        for part in (root, nxt):
            true = randn(B, n, d)
            b = (rand(B, n, d) * 2 - 1) * epsilon
            part[g] = {"true_observation": true, "perturbation": b, "observation": true + b}
        root[g]["action"] = low + (high - low) * rand(B, n, s.action_dim)
        flags = torch.zeros(B, n, 1, dtype=torch.bool)
        nxt[g].update(reward=randn(B, n, 1), done=flags.clone(), terminated=flags.clone(), truncated=flags.clone())
    root["next"] = nxt
    return TensorDict(root, batch_size=[B])
