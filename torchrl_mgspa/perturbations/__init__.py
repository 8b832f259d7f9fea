"""Perturbation functions f(s, b) and constraint sets B(ε, s) of an MG-SPA.

Pure tensor functions, no torchrl: every other layer (the transform, the losses, the attacks)
builds on these so that the paper's f1..f6 exist exactly once.

Shapes: ``s`` and ``b`` are ``(*batch, n_agents, obs_dim)``. A per-agent ε has shape ``(n_agents,)``;
a feature mask has shape ``(obs_dim,)`` or ``(n_agents, obs_dim)`` (``True`` = may be perturbed).
"""

from __future__ import annotations

from torchrl_mgspa.perturbations.functions import (
    PERTURBATION_FORMATS,
    fixed_gaussian,
    gaussian,
    laplace,
    linear,
    uniform,
    validate_sigma,
)
from torchrl_mgspa.perturbations.sets import NORMS, PerturbationSet

__all__ = [
    "NORMS",
    "PERTURBATION_FORMATS",
    "PerturbationSet",
    "fixed_gaussian",
    "gaussian",
    "laplace",
    "linear",
    "uniform",
    "validate_sigma",
]
