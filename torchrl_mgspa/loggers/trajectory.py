"""True vs perceived entity positions from mpe2 observations, for ``/eval/trajectory`` and ``/eval/scene``.

Supported observation layouts (mpe2 1.1 source, full observability, i.e. ``num_*_neighbors=None``):

* ``simple_spread``: ``[self_vel(2), self_pos(2), landmark_rel_pos(2*L), other_agents_rel_pos(2*(N-1)),
  comm(2*(N-1))]`` (``simple_spread.py: observation``).
* ``simple_tag``: ``[self_vel(2), self_pos(2), landmark_rel_pos(2*L), other_agents_rel_pos(2*(N-1)),
  good_agents_vel(2*#other good agents)]`` (``simple_tag.py: observation``); L = non-boundary obstacles.

Relative positions are ``entity.pos - self.pos``; "other agents" are in world order without the
observer; world order = ``env.possible_agents`` (simple_tag: adversaries first). An observer's
perceived absolute position of entity e is its perceived self position plus its perceived relative
position of e, both read from its PERTURBED observation s~.

Any other scenario falls back to layout ``"generic"``: each agent's own observation features 0 and 1
are reported as ``x, y`` under the entity name ``"<agent>:obs[0:2]"``. These are NOT positions in
general; the layout name says so in every record.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["SUPPORTED_SCENARIOS", "decode_positions", "trajectory_record", "trajectory_record_from_tensordict", "scene_update"]

SUPPORTED_SCENARIOS = ("simple_spread", "simple_tag")


def _scenario_name(scenario: str) -> str:
    base = str(scenario).rsplit("/", 1)[-1].rsplit(".", 1)[-1]
    return re.sub(r"_v\d+$", "", base)


def _infer_landmarks(scenario: str, obs_dim: int, observer: str, agent_names: Sequence[str]) -> int:
    n = len(agent_names)
    if scenario == "simple_spread":
        rest = obs_dim - 4 - 4 * (n - 1)  # vel, pos, others' rel pos and comm (dim_c = 2)
    else:  # simple_tag: velocities of the other GOOD agents follow the positions
        other_good = sum(1 for a in agent_names if a.startswith("agent") and a != observer)
        rest = obs_dim - 4 - 2 * (n - 1) - 2 * other_good
    if rest < 0 or rest % 2:
        raise ValueError(
            f"observation of size {obs_dim} does not fit the {scenario} layout with agents {list(agent_names)}; "
            "pass num_landmarks or check agent_names (world order, full observability only)"
        )
    return rest // 2


def decode_positions(
    obs: Sequence[float] | np.ndarray,
    *,
    scenario: str,
    observer: str,
    agent_names: Sequence[str],
    num_landmarks: int | None = None,
) -> dict[str, tuple[float, float]]:
    """Absolute positions of every entity as encoded in ``observer``'s observation ``obs``.

    Args:
        obs: one agent's observation (clean s or perturbed s~), 1-D.
        scenario: ``"simple_spread"`` or ``"simple_tag"`` (a ``_vN`` suffix is accepted).
        observer: the agent whose observation this is.
        agent_names: every agent in world order (``env.possible_agents``).
        num_landmarks: landmarks in the observation (inferred from its size if ``None``).

    Returns:
        entity name -> (x, y): ``observer``, the other agents, ``landmark_0..L-1``.
    """
    name = _scenario_name(scenario)
    if name not in SUPPORTED_SCENARIOS:
        raise ValueError(f"scenario must be one of {SUPPORTED_SCENARIOS} for position decoding; got {scenario!r}")
    if observer not in agent_names:
        raise ValueError(f"observer {observer!r} is not in agent_names {list(agent_names)}")
    o = np.asarray(obs, dtype=np.float64).ravel()
    L = _infer_landmarks(name, o.size, observer, agent_names) if num_landmarks is None else int(num_landmarks)
    others = [a for a in agent_names if a != observer]
    need = 4 + 2 * L + 2 * len(others)
    if o.size < need:
        raise ValueError(f"observation of size {o.size} is too short for {L} landmarks and {len(others)} other agents")
    self_pos = o[2:4]
    out = {observer: (float(self_pos[0]), float(self_pos[1]))}
    for j in range(L):
        p = self_pos + o[4 + 2 * j : 6 + 2 * j]
        out[f"landmark_{j}"] = (float(p[0]), float(p[1]))
    base = 4 + 2 * L
    for k, a in enumerate(others):
        p = self_pos + o[base + 2 * k : base + 2 * k + 2]
        out[a] = (float(p[0]), float(p[1]))
    return out


def _xy(p: tuple[float, float]) -> dict[str, float]:
    return {"x": p[0], "y": p[1]}


def trajectory_record(
    *,
    episode: int,
    step: int,
    scenario: str,
    agent_names: Sequence[str],
    true_obs: Mapping[str, Any],
    perceived_obs: Mapping[str, Any],
    num_landmarks: int | None = None,
) -> dict[str, Any]:
    """One ``/eval/trajectory`` record: true positions and each agent's perceived positions.

    Args:
        episode: episode index.
        step: step index in the episode.
        scenario: mpe2 scenario name; unsupported ones give the clearly labelled ``"generic"`` layout.
        agent_names: agents in world order.
        true_obs: agent -> clean observation s.
        perceived_obs: agent -> perturbed observation s~ (what its policy read).
        num_landmarks: see :func:`decode_positions`.
    """
    missing = [a for a in agent_names if a not in true_obs or a not in perceived_obs]
    if missing:
        raise ValueError(f"true_obs and perceived_obs need an observation for every agent; missing {missing}")
    name = _scenario_name(scenario)
    if name in SUPPORTED_SCENARIOS:
        layout = name
        ref = agent_names[0]
        true = {e: _xy(p) for e, p in decode_positions(true_obs[ref], scenario=name, observer=ref,
                                                     agent_names=agent_names, num_landmarks=num_landmarks).items()}
        perceived = {
            a: {e: _xy(p) for e, p in decode_positions(perceived_obs[a], scenario=name, observer=a,
                                                     agent_names=agent_names, num_landmarks=num_landmarks).items()}
            for a in agent_names
        }
    else:
        layout = "generic: obs[0:2] of each agent, NOT positions"
        def first2(o):
            o = np.asarray(o, dtype=np.float64).ravel()
            return (float(o[0]), float(o[1]) if o.size > 1 else 0.0)
        true = {f"{a}:obs[0:2]": _xy(first2(true_obs[a])) for a in agent_names}
        perceived = {a: {f"{a}:obs[0:2]": _xy(first2(perceived_obs[a]))} for a in agent_names}
    return {"episode": int(episode), "step": int(step), "scenario": str(scenario), "layout": layout,
            "true": true, "perceived": perceived}


def trajectory_record_from_tensordict(
    td,
    *,
    episode: int,
    step: int,
    scenario: str,
    groups: Sequence[str] | Mapping[str, Sequence[str]],
    num_landmarks: int | None = None,
) -> dict[str, Any]:
    """:func:`trajectory_record` from one step of a tensordict (layout of docs/design.md).

    Reads ``(g, "true_observation")`` (clean) and ``(g, "observation")`` (perturbed), shape ``(n, obs_dim)``.
    ``groups`` in world order (simple_tag: ``["adversary", "agent"]``); agents are named ``f"{g}_{i}"``
    unless a mapping group -> agent names is given.
    """
    true_obs, pert_obs, names = {}, {}, []
    for g in groups:
        obs = td.get((g, "observation"))
        true = td.get((g, "true_observation"), obs)
        agents = list(groups[g]) if isinstance(groups, Mapping) else [f"{g}_{i}" for i in range(obs.shape[-2])]
        for i, a in enumerate(agents):
            names.append(a)
            true_obs[a] = true[..., i, :].detach().cpu().numpy()
            pert_obs[a] = obs[..., i, :].detach().cpu().numpy()
    return trajectory_record(episode=episode, step=step, scenario=scenario, agent_names=names,
                             true_obs=true_obs, perceived_obs=pert_obs, num_landmarks=num_landmarks)


_COLORS = {"agent": (0.2, 0.4, 1.0), "adversary": (0.9, 0.2, 0.2), "landmark": (0.5, 0.5, 0.5)}


#: MPE entity radii (mpe2's ``entity.size``) per scenario module and kind; others use mpe2's default 0.05
_RADII = {"simple_spread": {"agent": 0.15, "landmark": 0.05},
          "simple_tag": {"adversary": 0.075, "agent": 0.05, "landmark": 0.2}}


def entity_radius(scenario: str | None, kind: str) -> float:
    """The radius of an MPE entity of ``kind`` (agent, adversary, landmark) in ``scenario``'s module."""
    base = (scenario or "").rsplit(".", 1)[-1]
    base = base.rsplit("_v", 1)[0] if base.rsplit("_v", 1)[-1].isdigit() else base
    return _RADII.get(base, {}).get(kind, 0.05)


def _sphere(p: Mapping[str, float], entity: str, alpha: float, scenario: str | None = None) -> dict[str, Any]:
    kind = "landmark" if entity.startswith("landmark") else ("adversary" if entity.startswith("adversary") else "agent")
    r, g, b = _COLORS[kind]
    d = 2 * entity_radius(scenario, kind)  # foxglove's sphere size is a diameter
    return {
        "pose": {"position": {"x": p["x"] or 0.0, "y": p["y"] or 0.0, "z": 0.0},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "size": {"x": d, "y": d, "z": d},
        "color": {"r": r, "g": g, "b": b, "a": alpha},
    }


def _entity(eid: str, spheres: list, timestamp_ns: int) -> dict[str, Any]:
    t = {"sec": timestamp_ns // 1_000_000_000, "nsec": timestamp_ns % 1_000_000_000}
    return {"timestamp": t, "frame_id": "world", "id": eid, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": spheres,
            "cylinders": [], "lines": [], "triangles": [], "texts": [], "models": []}


def scene_update(record: Mapping[str, Any], *, timestamp_ns: int) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` drawing a trajectory record: solid spheres at the true positions,
    translucent ones at each observer's perceived positions (entity ``perceived/<observer>``, which
    the 3D panel can toggle one by one)."""
    sc = record.get("scenario")
    entities = [_entity("true", [_sphere(p, e, 1.0, sc) for e, p in record["true"].items()], timestamp_ns)]
    for obs_name, pos in record["perceived"].items():
        entities.append(_entity(f"perceived/{obs_name}", [_sphere(p, e, 0.35, sc) for e, p in pos.items()],
                                timestamp_ns))
    return {"deletions": [], "entities": entities}
