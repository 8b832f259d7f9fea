"""State-adversary diagnostics: how close b is to the edge of B(ε), and how often its signs flip.

The probe is a fixed set of true observations (the first ones a run collects), so that a change
between two probes is a change of the state adversary, not of the data. For the L∞ box the ratio is
taken per feature, |b_k| / ε; for the L2 ball per agent, ‖b‖ / ε. Masked (never perturbed) features
are left out. A state adversary that has saturated has ratio ≈ 1 everywhere; one whose signs keep
flipping between probes has not settled on a direction.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

__all__ = ["SATURATION", "probe_state_adversaries"]

#: |b|/ε above which a feature (L∞) or an agent (L2) counts as saturated.
SATURATION = 0.95


def probe_state_adversaries(
    adversaries: Mapping[str, torch.nn.Module],
    states: Mapping[str, torch.Tensor],
    previous_signs: Mapping[str, torch.Tensor] | None = None,
) -> tuple[dict[str, dict[str, Any]], dict[str, torch.Tensor]]:
    """One probe of every group's state adversary on the fixed true observations ``states``.

    Args:
        adversaries: group -> :class:`~torchrl_mgspa.modules.adversary.StateAdversary`.
        states: group -> true observations ``(rows, n_agents, obs_dim)``.
        previous_signs: the signs the previous probe returned (``None``: first probe).

    Returns:
        ``(record, signs)``: ``record[group]`` holds ``mean_ratio`` (mean |b|/ε), ``saturated_share``
        (share with |b|/ε > :data:`SATURATION`) and ``sign_flip_share`` (share of perturbed features
        whose sign differs from the previous probe; ``None`` at the first probe); ``signs`` is the
        input of the next probe.
    """
    record: dict[str, dict[str, Any]] = {}
    signs: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        for g, adv in adversaries.items():
            s = states[g]
            b = adv.deterministic_perturbation(s)
            pset = adv.pset
            eps = pset.epsilon.to(b)
            eps = eps.view(-1, 1) if eps.ndim == 1 else eps  # per-agent radii apply row-wise
            mask = pset.mask.to(torch.bool).expand_as(b) if pset.mask is not None else torch.ones_like(b, dtype=torch.bool)
            if pset.norm == "linf":
                ratio = (b.abs() / eps)[mask]
            else:
                ratio = (b.norm(dim=-1, keepdim=True) / eps).squeeze(-1).reshape(-1)
            sign = torch.sign(b)
            flip = None
            if previous_signs is not None and g in previous_signs and previous_signs[g].shape == sign.shape:
                flip = float((sign != previous_signs[g])[mask].float().mean())
            record[g] = {"mean_ratio": float(ratio.mean()), "saturated_share": float((ratio > SATURATION).float().mean()),
                         "sign_flip_share": flip}
            signs[g] = sign
    return record, signs
