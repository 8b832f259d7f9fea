"""The paper's perturbation formats f(s, b) (f1, f2) and its test-time attacks (f4..f6).

f3 (Gaussian around a NON-optimal adversary's b) is :func:`gaussian` fed with the b of an earlier
adversary snapshot; the choice of snapshot lives in the evaluation layer, not here.
"""

from __future__ import annotations

import math

import torch

__all__ = ["PERTURBATION_FORMATS", "fixed_gaussian", "gaussian", "laplace", "linear", "uniform", "validate_sigma"]


def validate_sigma(sigma: float, *, name: str = "sigma") -> float:
    """Returns ``sigma`` as a float, or raises ValueError unless it is finite and >= 0."""
    try:
        value = float(sigma)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number >= 0, got {sigma!r}") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {sigma!r}")
    return value


def _masked(delta: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    return delta if mask is None else delta * mask.to(delta.dtype)


def linear(s: torch.Tensor, b: torch.Tensor, *, mask: torch.Tensor | None = None) -> torch.Tensor:
    """f1: s̃ = s + b. With b in B(ε) the result lies in the ε-set around s exactly."""
    return s + _masked(b, mask)


def gaussian(
    s: torch.Tensor,
    b: torch.Tensor,
    *,
    sigma: float = 1.0,
    mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """f2: s̃ ~ s + N(b, σ²I), reparameterised (s + b + σ·ξ) so gradients reach b."""
    sigma = validate_sigma(sigma)
    noise = torch.randn(s.shape, generator=generator, dtype=s.dtype, device=s.device) if sigma > 0 else 0.0
    return s + _masked(b + sigma * noise, mask)


def uniform(
    s: torch.Tensor,
    epsilon: float | torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """f4: s̃ = s + U(−ε, ε) per feature (test-time attack). ``epsilon`` may be per agent ``(n_agents,)``."""
    eps = torch.as_tensor(epsilon, dtype=s.dtype, device=s.device)
    if eps.ndim == 1:
        eps = eps.unsqueeze(-1)
    u = torch.rand(s.shape, generator=generator, dtype=s.dtype, device=s.device) * 2 - 1
    return s + _masked(eps * u, mask)


def fixed_gaussian(
    s: torch.Tensor,
    *,
    sigma: float = 1.0,
    mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """f5: s̃ = s + N(0, σ²I); σ = 1 is the paper's "randomly perturbed" environment."""
    sigma = validate_sigma(sigma)
    noise = torch.randn(s.shape, generator=generator, dtype=s.dtype, device=s.device)
    return s + _masked(sigma * noise, mask)


def laplace(
    s: torch.Tensor,
    b: torch.Tensor,
    *,
    scale: float = 1.0,
    mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """f6: s̃ ~ s + Laplace(b, scale), sampled by inverse CDF so a generator makes it reproducible."""
    scale = validate_sigma(scale, name="scale")
    u = torch.rand(s.shape, generator=generator, dtype=s.dtype, device=s.device) - 0.5
    # Inverse CDF of Laplace(0, 1); the clamp keeps log() finite at u = ±0.5.
    lap = -torch.sign(u) * torch.log1p(-2 * u.abs().clamp(max=0.5 - 1e-7))
    return s + _masked(b + scale * lap, mask)


#: Training-time formats of the paper: name -> f(s, b, **kw).
PERTURBATION_FORMATS = {"linear": linear, "gaussian": gaussian}
