"""The constraint set B(ε, s): an L∞ box or an L2 ball around the true state."""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["NORMS", "PerturbationSet"]

NORMS = ("linf", "l2")


def _as_epsilon(epsilon: float | Sequence[float] | torch.Tensor, n_agents: int | None) -> torch.Tensor:
    eps = torch.as_tensor(epsilon, dtype=torch.float32).detach().clone()
    if eps.ndim > 1:
        raise ValueError(f"epsilon must be a scalar or one value per agent (1-D), got shape {tuple(eps.shape)}")
    if not bool(torch.isfinite(eps).all()) or bool((eps <= 0).any()):
        raise ValueError(f"epsilon must be finite and > 0, got {eps.tolist()}")
    if eps.ndim == 1:
        if n_agents is None:
            raise ValueError("a per-agent epsilon needs n_agents to check its size")
        if eps.numel() != n_agents:
            raise ValueError(
                f"per-agent epsilon has {eps.numel()} values but the group has n_agents={n_agents}; "
                f"give a scalar or exactly {n_agents} values"
            )
    return eps


class PerturbationSet(torch.nn.Module):
    """B(ε, s) = {s̃ : ‖s̃ − s‖ ≤ ε}, seen as a set of admissible perturbations b = s̃ − s.

    The adversary's raw output is mapped into the set by :meth:`squash`, which is smooth and has
    non-zero gradient everywhere (tanh for the box, a radial tanh for the ball). The public code clips
    instead, which zeroes the gradient as soon as the adversary saturates. :meth:`project` is the
    Euclidean projection, used after exploration noise where no gradient is needed.

    Args:
        epsilon: radius, a scalar or one value per agent (heterogeneous adversaries).

    Keyword Args:
        norm: ``"linf"`` (box, the public code's choice and the default) or ``"l2"`` (ball).
        mask: optional boolean mask of the observation features that may be perturbed,
            shape ``(obs_dim,)`` or ``(n_agents, obs_dim)``. Default: all features.
        n_agents: number of agents in the group; required to check a per-agent ε or mask.
        obs_dim: observation size; required to check a mask.

    Examples:
        >>> pset = PerturbationSet(0.5, norm="l2")
        >>> b = pset.squash(torch.randn(8, 3, 18) * 10)
        >>> bool((b.norm(dim=-1) <= 0.5 + 1e-6).all())
        True
    """

    def __init__(
        self,
        epsilon: float | Sequence[float] | torch.Tensor,
        *,
        norm: str = "linf",
        mask: torch.Tensor | Sequence[bool] | None = None,
        n_agents: int | None = None,
        obs_dim: int | None = None,
    ) -> None:
        super().__init__()
        if norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
        self.norm = norm
        self.n_agents = n_agents
        self.obs_dim = obs_dim
        eps = _as_epsilon(epsilon, n_agents)
        self.register_buffer("epsilon", eps)
        if mask is not None:
            mask_t = torch.as_tensor(mask, dtype=torch.bool)
            if obs_dim is None:
                raise ValueError("a feature mask needs obs_dim to check its size")
            ok_shapes = [(obs_dim,)] + ([(n_agents, obs_dim)] if n_agents is not None else [])
            if tuple(mask_t.shape) not in ok_shapes:
                raise ValueError(
                    f"mask must have shape {' or '.join(str(s) for s in ok_shapes)}, got {tuple(mask_t.shape)}"
                )
            if not bool(mask_t.any()):
                raise ValueError("mask must allow at least one observation feature to be perturbed")
            self.register_buffer("mask", mask_t)
        else:
            self.mask = None

    # ε broadcast to (..., n_agents, 1) so that per-agent radii apply row-wise.
    def _eps(self, like: torch.Tensor) -> torch.Tensor:
        eps = self.epsilon.to(like)
        return eps.unsqueeze(-1) if eps.ndim == 1 else eps

    def _apply_mask(self, b: torch.Tensor) -> torch.Tensor:
        return b if self.mask is None else b * self.mask.to(b.dtype)

    def check_obs(self, obs: torch.Tensor, *, name: str = "observation") -> None:
        """Raises ValueError when ``obs`` does not fit this set's agent count or feature size."""
        if self.obs_dim is not None and obs.shape[-1] != self.obs_dim:
            raise ValueError(f"{name} has {obs.shape[-1]} features but the perturbation set expects obs_dim={self.obs_dim}")
        if self.epsilon.ndim == 1 and (obs.ndim < 2 or obs.shape[-2] != self.epsilon.numel()):
            raise ValueError(f"{name} of shape {tuple(obs.shape)} does not have n_agents={self.epsilon.numel()} at dim -2")

    def squash(self, raw: torch.Tensor) -> torch.Tensor:
        """Maps an unconstrained tensor into the set, differentiably."""
        eps = self._eps(raw)
        if self.norm == "linf":
            return self._apply_mask(eps * torch.tanh(raw))
        raw = self._apply_mask(raw)
        n = raw.norm(dim=-1, keepdim=True)
        # tanh(n)/n -> 1 as n -> 0; the clamp keeps the ratio finite without a branch.
        scale = torch.where(n > 1e-6, torch.tanh(n) / n.clamp_min(1e-6), torch.ones_like(n))
        return eps * scale * raw

    def project(self, b: torch.Tensor) -> torch.Tensor:
        """Euclidean projection of ``b`` onto the set (not meant for gradients)."""
        eps = self._eps(b)
        b = self._apply_mask(b)
        if self.norm == "linf":
            return torch.maximum(torch.minimum(b, eps), -eps)
        n = b.norm(dim=-1, keepdim=True)
        return b * torch.clamp(eps / n.clamp_min(1e-12), max=1.0)

    def contains(self, b: torch.Tensor, *, atol: float = 1e-5) -> torch.Tensor:
        """Boolean tensor ``(*batch, n_agents)``: whether each agent's b lies in the set."""
        eps = self._eps(b).squeeze(-1) if self.epsilon.ndim == 1 else self.epsilon.to(b)
        size = b.abs().amax(dim=-1) if self.norm == "linf" else b.norm(dim=-1)
        inside = size <= eps + atol
        if self.mask is not None:
            inside = inside & ((b * (~self.mask).to(b.dtype)).abs().amax(dim=-1) <= atol)
        return inside

    def size(self, b: torch.Tensor) -> torch.Tensor:
        """‖b‖ in this set's norm, per agent."""
        return b.abs().amax(dim=-1) if self.norm == "linf" else b.norm(dim=-1)

    @property
    def max_epsilon(self) -> float:
        return float(self.epsilon.max())

    def extra_repr(self) -> str:
        eps = self.epsilon.tolist()
        return f"epsilon={eps}, norm={self.norm!r}, masked={self.mask is not None}"

