"""The per-team episode statistics that ``mgspa train``'s summary and ``mgspa inspect`` both report.

Opposing teams (pp's predators and prey, pd's MPE adversary agent and good agents) are never averaged
together: every statistic is per group. Torch-free, so ``mgspa inspect`` stays light.

- ``last_mean``: the mean team reward of the last ``K = min(LAST_K, n)`` episodes (exploring policy,
  the episodes as trained), named "mean of the last K episodes" everywhere;
- ``final``: the team reward of the final episode alone;
- ``best``: the best episode's team reward.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

__all__ = ["LAST_K", "team_reward_stats"]

#: episodes in "mean of the last K episodes"
LAST_K = 100


def team_reward_stats(team_rewards: Iterable[Mapping[str, float | None]], k: int = LAST_K) -> dict:
    """Per-team statistics of a sequence of episodes' ``team_reward`` maps (oldest first).

    Returns:
        ``{"episodes": n, "last_k": K, "last_mean": {group: mean of its last K values},
        "final": {group: last value}, "best": {group: max}}`` (``None`` values are skipped).
    """
    per: dict[str, list[float]] = {}
    n = 0
    for tr in team_rewards:
        n += 1
        for g, v in tr.items():
            if v is not None:
                per.setdefault(g, []).append(float(v))
    k_used = min(k, n)
    return {
        "episodes": n,
        "last_k": k_used,
        "last_mean": {g: sum(v[-k:]) / len(v[-k:]) for g, v in per.items() if v},
        "final": {g: v[-1] for g, v in per.items() if v},
        "best": {g: max(v) for g, v in per.items() if v},
    }
