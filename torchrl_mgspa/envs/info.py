"""Per-group sizes of a scenario, read from the specs of the environment that ``make_env`` builds."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

from torchrl.envs import EnvBase

from torchrl_mgspa.envs.factory import make_env

__all__ = ["GroupInfo", "scenario_info", "groups_of"]


@dataclasses.dataclass(frozen=True)
class GroupInfo:
    """What one agent group of an environment looks like.

    Attributes:
        n_agents: agents in the group.
        obs_dim: size of each agent's ``(group, "observation")``.
        action_dim: size of each agent's ``(group, "action")``.
        action_low: lower action bound per action dimension, of the group's first agent (in every
            scenario of the table all agents of a group share their bounds; tests/test_envs.py checks).
        action_high: upper action bound per action dimension, likewise.
    """

    n_agents: int
    obs_dim: int
    action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (bounds as lists)."""
        d = dataclasses.asdict(self)
        d["action_low"], d["action_high"] = list(self.action_low), list(self.action_high)
        return d


def groups_of(env: EnvBase) -> dict[str, GroupInfo]:
    """The :class:`GroupInfo` of every group of ``env``, from its observation and action specs.

    Works on any env with torchrl's multi-agent layout (``(group, "observation")`` and
    ``(group, "action")`` of shape ``(*B, n, dim)``), batched or not.
    """
    obs_spec = env.full_observation_spec
    act_spec = env.full_action_spec
    out = {}
    for group in act_spec.keys():
        if (group, "action") not in act_spec.keys(True, True) or (group, "observation") not in obs_spec.keys(True, True):
            continue
        act = act_spec[group, "action"]
        obs = obs_spec[group, "observation"]
        batch = len(env.batch_size)
        low = act.space.low.reshape(-1, *act.shape[batch:])
        high = act.space.high.reshape(-1, *act.shape[batch:])
        out[group] = GroupInfo(
            n_agents=int(act.shape[-2]),
            obs_dim=int(obs.shape[-1]),
            action_dim=int(act.shape[-1]),
            action_low=tuple(float(x) for x in low[0, 0]),
            action_high=tuple(float(x) for x in high[0, 0]),
        )
    return out


@functools.lru_cache(maxsize=64)
def _cached_info(scenario: str, backend: str, kw: tuple) -> dict[str, GroupInfo]:
    env = make_env(scenario, backend=backend, num_envs=1, **dict(kw))
    try:
        return groups_of(env)
    finally:
        env.close()


def scenario_info(scenario: str, backend: str = "mpe2", **scenario_kwargs: Any) -> dict[str, GroupInfo]:
    """Per-group agent count, observation and action sizes and action bounds of a scenario.

    The sizes are read from the specs of the env :func:`~torchrl_mgspa.envs.make_env` builds (one
    env, cached per scenario, backend and keywords), never from a table.

    Args:
        scenario: a short name or an mpe2 module name, as for ``make_env``.
        backend: ``"mpe2"`` or ``"vmas"``.
        **scenario_kwargs: the backend's scenario keywords, as for ``make_env``.

    Examples:
        >>> info = scenario_info("pd")
        >>> info["agent"].n_agents, info["agent"].obs_dim, info["agent"].action_dim
        (2, 10, 5)
    """
    try:
        key = tuple(sorted(scenario_kwargs.items()))
        hash(key)
    except TypeError:  # unhashable keyword values: build without the cache
        env = make_env(scenario, backend=backend, num_envs=1, **scenario_kwargs)
        try:
            return groups_of(env)
        finally:
            env.close()
    return dict(_cached_info(scenario, backend, key))
