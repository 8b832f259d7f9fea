"""Builders of the ``/train/episode``, ``/eval/episode`` and ``/train/update`` records.

They compute the derived fields the same way everywhere: team reward = MEAN over the group's agents
of their episode returns, state adversary reward = -(agent return), perturbation size = per-step
norm of s~ - s (the perturbation actually applied, whatever f was), summarised by mean and max.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_mgspa.perturbations.sets import NORMS

__all__ = ["episode_record", "episode_record_from_tensordict", "episode_records_from_tensordict", "update_record"]


def _f(x: Any) -> float:
    if isinstance(x, torch.Tensor):
        return float(x.detach().reshape(()).item()) if x.numel() == 1 else _bad(x)
    return float(x)


def _bad(x):
    raise ValueError(f"expected a single number; got a tensor of shape {tuple(x.shape)}")


def episode_record(
    *,
    episode: int,
    frames: int,
    rewards: Mapping[str, float],
    groups: Mapping[str, Sequence[str]],
    perturbation_norms: Mapping[str, Sequence[float] | torch.Tensor] | None = None,
    perturbation_norm: str = "l2",
    steps: int | None = None,
    wall_time: float | None = None,
    extra: Mapping[str, Any] | None = None,
    _perturbation_summary: dict[str, dict[str, float]] | None = None,
) -> dict[str, Any]:
    """Build an episode record.

    Args:
        episode: episode index.
        frames: env frames collected so far.
        rewards: agent name -> episode return.
        groups: group name -> agent names (e.g. ``{"agent": ["agent_0", "agent_1"]}``).
        perturbation_norms: agent name -> the per-step ``||s~ - s||`` of this episode (``None``: no
            state adversary, the field is omitted).
        perturbation_norm: ``"l2"`` or ``"linf"``: which norm ``perturbation_norms`` holds.
        steps: episode length.
        wall_time: seconds since start (the logger fills it in if ``None``).
        extra: free-form additional fields.

    Examples:
        >>> r = episode_record(episode=0, frames=25, rewards={"agent_0": -2.0, "agent_1": -4.0},
        ...                    groups={"agent": ["agent_0", "agent_1"]})
        >>> r["team_reward"], r["state_adversary_reward"]
        ({'agent': -3.0}, {'agent_0': 2.0, 'agent_1': 4.0})
    """
    if perturbation_norm not in NORMS:
        raise ValueError(f"perturbation_norm must be one of {NORMS}; got {perturbation_norm!r}")
    reward = {str(a): _f(r) for a, r in rewards.items()}
    team = {}
    for g, agents in groups.items():
        missing = [a for a in agents if a not in reward]
        if missing or not agents:
            raise ValueError(f"groups[{g!r}] names agents {missing or '[]'} without a reward; rewards has {sorted(reward)}")
        team[str(g)] = sum(reward[a] for a in agents) / len(agents)
    rec: dict[str, Any] = {
        "episode": int(episode),
        "frames": int(frames),
        "reward": reward,
        "team_reward": team,
        "state_adversary_reward": {a: -r for a, r in reward.items()},
    }
    if steps is not None:
        rec["steps"] = int(steps)
    if wall_time is not None:
        rec["wall_time"] = float(wall_time)
    if perturbation_norms is not None:
        pert = {}
        for a, norms in perturbation_norms.items():
            t = torch.as_tensor(norms, dtype=torch.float64).flatten()
            if t.numel() == 0:
                raise ValueError(f"perturbation_norms[{a!r}] is empty")
            pert[str(a)] = {"mean": float(t.mean()), "max": float(t.max())}
        rec["perturbation_norm"] = perturbation_norm
        rec["perturbation"] = pert
    elif _perturbation_summary is not None:
        rec["perturbation_norm"] = perturbation_norm
        rec["perturbation"] = _perturbation_summary
    if extra:
        rec["extra"] = dict(extra)
    return rec


def episode_record_from_tensordict(
    rollout: TensorDictBase,
    *,
    episode: int,
    frames: int,
    groups: Sequence[str] | Mapping[str, Sequence[str]],
    perturbation_norm: str = "l2",
    wall_time: float | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Build an episode record from one episode of a rollout in the layout of docs/design.md.

    Reads ``("next", g, "reward")`` of shape ``(T, n, 1)`` and, when present, ``(g, "observation")``
    and ``(g, "true_observation")`` of shape ``(T, n, obs_dim)`` (their difference is the applied
    perturbation s~ - s).

    Args:
        rollout: a single episode, batch shape ``(T,)``.
        episode: episode index.
        frames: env frames so far.
        groups: group names (agents are named ``f"{g}_{i}"``, mpe2's naming) or group -> agent names.
        perturbation_norm: ``"l2"`` or ``"linf"``.
        wall_time: see :func:`episode_record`.
        extra: see :func:`episode_record`.
    """
    if rollout.batch_dims != 1:
        raise ValueError(f"rollout must be one episode with batch shape (T,); got batch_size {tuple(rollout.batch_size)}")
    return episode_records_from_tensordict(rollout.unsqueeze(0), first_episode=episode, frames=frames, groups=groups,
                                           perturbation_norm=perturbation_norm, wall_time=wall_time, extra=extra)[0]


def episode_records_from_tensordict(
    rollouts: TensorDictBase,
    *,
    first_episode: int,
    frames: int,
    groups: Sequence[str] | Mapping[str, Sequence[str]],
    perturbation_norm: str = "l2",
    wall_time: float | None = None,
    extra: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """:func:`episode_record_from_tensordict` for E episodes of equal length at once (a vectorised
    env's batch, batch shape ``(E, T)``): records of episodes ``first_episode, ..., first_episode + E - 1``.

    Each group's returns and perturbation sizes are reduced for all E episodes in one pass and
    converted with one ``tolist()``: per-episode tensor ops cost ~10x more, and a 60-env batch
    ends 60 episodes at once.
    """
    if rollouts.batch_dims != 2:
        raise ValueError(f"rollouts must have batch shape (episodes, T); got batch_size {tuple(rollouts.batch_size)}")
    if perturbation_norm not in NORMS:
        raise ValueError(f"perturbation_norm must be one of {NORMS}; got {perturbation_norm!r}")
    n_ep, steps = rollouts.shape
    rewards: list[dict[str, float]] = [{} for _ in range(n_ep)]
    names: dict[str, list[str]] = {}
    summary: list[dict[str, dict[str, float]]] = [{} for _ in range(n_ep)]
    has_pert = False
    for g in groups:
        r = rollouts.get(("next", g, "reward"), None)
        if r is None:
            raise ValueError(f"rollout has no ('next', {g!r}, 'reward'); groups must name the env's groups")
        r = r.reshape(n_ep, steps, r.shape[2])  # (E, T, n)
        agents = list(groups[g]) if isinstance(groups, Mapping) else [f"{g}_{i}" for i in range(r.shape[2])]
        if len(agents) != r.shape[2]:
            raise ValueError(f"groups[{g!r}] names {len(agents)} agents but the reward has {r.shape[2]}")
        names[g] = agents
        for rec, returns in zip(rewards, r.double().sum(1).tolist()):
            rec.update(zip(agents, returns))
        obs, true = rollouts.get((g, "observation"), None), rollouts.get((g, "true_observation"), None)
        if obs is not None and true is not None:
            has_pert = True
            d = (obs - true).double()
            n = d.norm(dim=-1) if perturbation_norm == "l2" else d.abs().amax(dim=-1)  # (E, T, n)
            for rec, means, maxes in zip(summary, n.mean(1).tolist(), n.amax(1).tolist()):
                for a, m, mx in zip(agents, means, maxes):
                    rec[a] = {"mean": m, "max": mx}
    return [
        episode_record(
            episode=first_episode + k,
            frames=frames,
            rewards=rewards[k],
            groups=names,
            perturbation_norm=perturbation_norm,
            steps=steps,
            _perturbation_summary=summary[k] if has_pert else None,
            wall_time=wall_time,
            extra=extra,
        )
        for k in range(n_ep)
    ]


def update_record(
    *,
    update: int,
    frames: int,
    losses: Mapping[str, Any],
    critic_values: Mapping[str, Any] | None = None,
    grad_norms: Mapping[str, Any] | None = None,
    learning_rates: Mapping[str, Any] | None = None,
    wall_time: float | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Build an update-round record; tensors (0-d or one element) become floats.

    ``losses`` may be the TensorDict a torchrl ``LossModule`` returns: every tensor entry is kept as
    its mean (nested keys joined with ``/``), so diagnostics such as ``pred_value`` appear too.
    """
    if isinstance(losses, TensorDictBase):
        flat = losses.flatten_keys("/")
        losses = {k: v.detach().mean() for k, v in flat.items() if isinstance(v, torch.Tensor)}
    rec: dict[str, Any] = {"update": int(update), "frames": int(frames), "losses": {str(k): _f(v) for k, v in losses.items()}}
    for key, val in (("critic_values", critic_values), ("grad_norms", grad_norms), ("learning_rates", learning_rates)):
        if val is not None:
            rec[key] = {str(k): _f(v) for k, v in val.items()}
    if wall_time is not None:
        rec["wall_time"] = float(wall_time)
    if extra:
        rec["extra"] = dict(extra)
    return rec
