"""History-dependent policies (paper, section "History-dependent-policy-based Robust Equilibrium", h = 4).

torchrl's ``CatFrames`` does the work; this helper only fixes the choices that matter for an MG-SPA:
it stacks the PERTURBED observations s̃_{t-h+1..t} (what agent i may remember), so it must come AFTER
:class:`~torchrl_mgspa.transforms.StatePerturbation`; it concatenates on the feature dim (-1) of the
nested per-group keys, and it names the root ``"_reset"`` key, because a multi-agent env has one reset
key per group and CatFrames refuses to guess.
"""

from __future__ import annotations

from collections.abc import Sequence

from torchrl.envs.transforms import CatFrames

__all__ = ["history_transform"]


def history_transform(
    groups: Sequence[str],
    h: int,
    *,
    in_key: str = "observation",
    out_key: str = "observation_history",
    reset_key: str | tuple[str, ...] = "_reset",
    padding: str = "same",
) -> CatFrames:
    """A ``CatFrames`` writing ``(g, out_key)`` of shape ``(*B, n_agents, h * obs_dim)`` for every group.

    The newest frame is last: ``(g, out_key)[..., -obs_dim:] == (g, in_key)``. After a reset the history is
    padded with the first observation (``padding="same"``; ``"constant"`` pads with zeros). The default
    ``out_key`` keeps ``(g, "observation")`` the single perturbed frame of the package's key layout; point
    the actors' ``in_keys`` at ``(g, "observation_history")``.

    Args:
        groups: the groups whose perturbed observations are stacked.
        h: history length (the paper uses 4; 1 gives back the Markov policy's input).

    Keyword Args:
        in_key: the per-group key to stack (default ``"observation"``, i.e. s̃ after StatePerturbation).
        out_key: the per-group key written.
        reset_key: the env's reset key (root ``"_reset"`` for the mpe2 and VMAS envs of this package).
        padding: ``"same"`` or ``"constant"``.

    Examples:
        >>> env = TransformedEnv(base_env, StatePerturbation(adversaries=advs))  # doctest: +SKIP
        >>> env.append_transform(history_transform(["agent"], 4))  # doctest: +SKIP
        >>> env.reset()["agent", "observation_history"].shape  # doctest: +SKIP
        torch.Size([3, 72])
    """
    groups = list(groups)
    if not groups or not all(isinstance(g, str) and g for g in groups):
        raise ValueError(f"groups must be a non-empty list of group names, got {groups!r}")
    if len(set(groups)) != len(groups):
        raise ValueError(f"groups has duplicates: {groups!r}")
    if isinstance(h, bool) or not isinstance(h, int) or h < 1:
        raise ValueError(f"h (history length) must be a positive integer, got {h!r}")
    if padding not in ("same", "constant"):
        raise ValueError(f"padding must be one of ('same', 'constant'), got {padding!r}")
    if out_key == in_key:
        raise ValueError(
            f"out_key must differ from in_key={in_key!r}: (g, {in_key!r}) stays the single perturbed frame"
        )
    return CatFrames(
        N=h,
        dim=-1,
        in_keys=[(g, in_key) for g in groups],
        out_keys=[(g, out_key) for g in groups],
        padding=padding,
        reset_key=reset_key,
    )
