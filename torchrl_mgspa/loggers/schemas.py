"""JSON schemas of the MCAP channels written by :class:`~torchrl_mgspa.loggers.MCAPLogger`.

Every channel is JSON-encoded (``message_encoding="json"``) and carries a JSON schema
(``schema encoding="jsonschema"``), so the Foxglove app and any MCAP tool can decode and plot it.
The same dicts are used for registration in the file and, in the tests, for validation with
``jsonschema``. ``jsonschema`` itself is only needed by :func:`validate_record` (a test dependency).

Topics:

* ``/train/episode``, ``/eval/episode`` -> :data:`EPISODE_SCHEMA`
* ``/train/update`` -> :data:`UPDATE_SCHEMA`
* ``/eval/trajectory`` -> :data:`TRAJECTORY_SCHEMA` (plottable positions, true and perceived)
* ``/eval/scene`` -> :data:`SCENE_UPDATE_SCHEMA` (``foxglove.SceneUpdate``, for the 3D panel)
* ``/rmaq/episode`` -> :data:`RMAQ_EPISODE_SCHEMA` (permissive: an episode index plus anything)
* ``/scalar/<name>``, ``/histogram/<name>``, ``/video/<name>``, ``/hparams`` -> the torchrl
  ``Logger`` methods
* any other topic given to ``log_record`` -> :func:`permissive_schema`

Floats that are not finite (NaN, inf) have no JSON spelling; the logger writes them as ``null``,
which is why the float fields below accept ``null``.

The dicts here describe every valid record (maps keyed by agent, group or loss name use
``additionalProperties``). The schema WRITTEN into a file is :func:`specialise_schema` of it for the
topic's first record: Foxglove's JSON-schema parser (``parseJsonSchema.ts`` of foxglove/studio) needs
``properties`` on every object, one string ``type`` per field and ``items`` on every array, so the
agent/group/loss names of the run become explicit properties there.
"""

from __future__ import annotations

import copy
from typing import Any

__all__ = [
    "EPISODE_SCHEMA",
    "UPDATE_SCHEMA",
    "TRAJECTORY_SCHEMA",
    "SCENE_UPDATE_SCHEMA",
    "RAW_IMAGE_SCHEMA",
    "RMAQ_EPISODE_SCHEMA",
    "SCALAR_SCHEMA",
    "HISTOGRAM_SCHEMA",
    "HPARAMS_SCHEMA",
    "SCHEMA_REGISTRY",
    "TOPIC_SCHEMAS",
    "schema_for_topic",
    "permissive_schema",
    "validate_record",
    "specialise_schema",
]

_NUM = {"type": ["number", "null"]}
_NUM_MAP = {"type": "object", "additionalProperties": _NUM}
_INT = {"type": "integer", "minimum": 0}
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
    "required": ["sec", "nsec"],
}

EPISODE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.Episode",
    "description": (
        "One finished episode. Rewards are episode returns (sum over steps). team_reward[g] is the MEAN "
        "over group g's agents of their returns. perturbation[i] summarises ||s~ - s|| (the perturbation "
        "actually applied to agent i's observation, norm given by perturbation_norm) over the steps. "
        "state_adversary_reward[i] is the return of agent i's state adversary (= -reward[i]); these are "
        "the paper's state-perturbation adversaries, not MPE's 'adversary' agents."
    ),
    "type": "object",
    "properties": {
        "episode": {**_INT, "description": "episode index (0-based, continues across resumed segments)"},
        "frames": {**_INT, "description": "env frames (agent-steps of the env, summed over envs) so far"},
        "steps": {**_INT, "description": "length of this episode in env steps"},
        "wall_time": {**_NUM, "description": "seconds since the logger was created"},
        "reward": {**_NUM_MAP, "description": "episode return per agent name"},
        "team_reward": {**_NUM_MAP, "description": "mean episode return over each group's agents"},
        "perturbation_norm": {"type": "string", "enum": ["l2", "linf"]},
        "perturbation": {
            "type": "object",
            "description": "per agent: mean and max over steps of ||s~ - s||",
            "additionalProperties": {
                "type": "object",
                "properties": {"mean": _NUM, "max": _NUM},
                "required": ["mean", "max"],
                "additionalProperties": False,
            },
        },
        "state_adversary_reward": {**_NUM_MAP, "description": "state adversary return per agent (= -reward)"},
        "extra": {"type": "object", "description": "free-form extra fields"},
    },
    "required": ["episode", "frames", "reward", "team_reward"],
    "additionalProperties": False,
}

UPDATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.Update",
    "description": "One update round: every loss term, critic values, gradient norms and learning rates.",
    "type": "object",
    "properties": {
        "update": {**_INT, "description": "update round index"},
        "frames": {**_INT, "description": "env frames collected when this update ran"},
        "wall_time": _NUM,
        "losses": {**_NUM_MAP, "description": "every loss term, e.g. loss_actor/agent"},
        "critic_values": _NUM_MAP,
        "grad_norms": _NUM_MAP,
        "learning_rates": _NUM_MAP,
        "extra": {"type": "object"},
    },
    "required": ["update", "frames", "losses"],
    "additionalProperties": False,
}

_XY = {
    "type": "object",
    "properties": {"x": _NUM, "y": _NUM},
    "required": ["x", "y"],
    "additionalProperties": False,
}

TRAJECTORY_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.Trajectory",
    "description": (
        "One env step of an evaluation episode. true[e] is entity e's position in the world; "
        "perceived[i][e] is where observer agent i believes entity e is, decoded from its PERTURBED "
        "observation. layout names the observation layout used to decode positions; 'generic' means the "
        "scenario is not supported and the 'positions' are the first observation features, NOT positions."
    ),
    "type": "object",
    "properties": {
        "episode": _INT,
        "step": _INT,
        "scenario": {"type": "string"},
        "layout": {"type": "string"},
        "true": {"type": "object", "additionalProperties": _XY},
        "perceived": {"type": "object", "additionalProperties": {"type": "object", "additionalProperties": _XY}},
    },
    "required": ["episode", "step", "layout", "true", "perceived"],
    "additionalProperties": False,
}

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}, "required": list("rgba")}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}, "required": ["position", "orientation"]}

# The subset of Foxglove's foxglove.SceneUpdate JSON schema that we use (spheres; the other primitive
# lists are written as empty arrays). The Foxglove app recognises the schema by its NAME; the fields
# follow its schema.
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.SceneUpdate",
    "type": "object",
    "properties": {
        "deletions": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {"timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}},
            },
        },
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {
                        "type": "array",
                        "items": {"type": "object", "properties": {"key": {"type": "string"}, "value": {"type": "string"}}},
                    },
                    "spheres": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
                            "required": ["pose", "size", "color"],
                        },
                    },
                },
                "required": ["timestamp", "frame_id", "id", "spheres"],
            },
        },
    },
    "required": ["deletions", "entities"],
}

RAW_IMAGE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.RawImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 1},
        "height": {"type": "integer", "minimum": 1},
        "encoding": {"type": "string", "enum": ["rgb8", "mono8"]},
        "step": {"type": "integer", "minimum": 1},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["timestamp", "frame_id", "width", "height", "encoding", "step", "data"],
}

RMAQ_EPISODE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.RMAQEpisode",
    "description": "One episode of the tabular RMAQ learner; fields beyond 'episode' are free-form.",
    "type": "object",
    "properties": {"episode": _INT},
    "required": ["episode"],
    "additionalProperties": True,
}

STATE_ADVERSARY_PROBE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.StateAdversaryProbe",
    "description": "The state adversaries on a fixed set of true observations (training.diagnostics): mean |b|/eps, "
                   "share with |b|/eps > 0.95, share of b's signs flipped since the previous probe (null at the first).",
    "type": "object",
    "properties": {
        "episode": _INT,
        "frames": _INT,
        "update": _INT,
        "groups": {"type": "object", "additionalProperties": {
            "type": "object",
            "properties": {"mean_ratio": _NUM, "saturated_share": _NUM, "sign_flip_share": _NUM},
            "required": ["mean_ratio", "saturated_share", "sign_flip_share"],
            "additionalProperties": False,
        }},
    },
    "required": ["episode", "frames", "update", "groups"],
    "additionalProperties": False,
}

SCALAR_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.Scalar",
    "type": "object",
    "properties": {"name": {"type": "string"}, "value": _NUM, "step": {"type": ["integer", "null"]}},
    "required": ["name", "value", "step"],
    "additionalProperties": False,
}

HISTOGRAM_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.Histogram",
    "type": "object",
    "properties": {
        "name": {"type": "string"},
        "step": {"type": ["integer", "null"]},
        "count": _INT,
        "min": _NUM,
        "max": _NUM,
        "mean": _NUM,
        "std": _NUM,
        "bin_edges": {"type": "array", "items": _NUM},
        "counts": {"type": "array", "items": _INT},
    },
    "required": ["name", "step", "count", "bin_edges", "counts"],
    "additionalProperties": False,
}

HPARAMS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "torchrl_mgspa.HParams",
    "type": "object",
    "properties": {"hparams": {"type": "object"}},
    "required": ["hparams"],
    "additionalProperties": False,
}

#: schema name (as registered in the MCAP file) -> JSON schema dict
SCHEMA_REGISTRY: dict[str, dict[str, Any]] = {
    s["title"]: s
    for s in (
        EPISODE_SCHEMA,
        UPDATE_SCHEMA,
        TRAJECTORY_SCHEMA,
        SCENE_UPDATE_SCHEMA,
        RAW_IMAGE_SCHEMA,
        RMAQ_EPISODE_SCHEMA,
        STATE_ADVERSARY_PROBE_SCHEMA,
        SCALAR_SCHEMA,
        HISTOGRAM_SCHEMA,
        HPARAMS_SCHEMA,
    )
}

#: fixed topic -> schema name
TOPIC_SCHEMAS: dict[str, str] = {
    "/train/episode": "torchrl_mgspa.Episode",
    "/eval/episode": "torchrl_mgspa.Episode",
    "/train/update": "torchrl_mgspa.Update",
    "/eval/trajectory": "torchrl_mgspa.Trajectory",
    "/eval/scene": "foxglove.SceneUpdate",
    "/rmaq/episode": "torchrl_mgspa.RMAQEpisode",
    "/train/state_adversary": "torchrl_mgspa.StateAdversaryProbe",
    "/hparams": "torchrl_mgspa.HParams",
}

#: topic prefix -> schema name (the torchrl Logger methods, one channel per metric name)
_PREFIX_SCHEMAS = {
    "/scalar/": "torchrl_mgspa.Scalar",
    "/histogram/": "torchrl_mgspa.Histogram",
    "/video/": "foxglove.RawImage",
}


def permissive_schema(topic: str) -> dict[str, Any]:
    """The schema given to a topic nobody registered: any JSON object."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"torchrl_mgspa.Record{topic.replace('/', '.')}",
        "description": f"free-form records of topic {topic} (auto-generated permissive schema)",
        "type": "object",
        "additionalProperties": True,
    }


def schema_for_topic(topic: str) -> dict[str, Any]:
    """The JSON schema used for ``topic`` (a deep copy: callers may not mutate the registry).

    Raises:
        ValueError: if ``topic`` does not start with ``"/"``.
    """
    if not isinstance(topic, str) or not topic.startswith("/") or len(topic) < 2:
        raise ValueError(f"topic must be a string starting with '/', e.g. '/train/episode'; got {topic!r}")
    name = TOPIC_SCHEMAS.get(topic)
    if name is None:
        for prefix, pname in _PREFIX_SCHEMAS.items():
            if topic.startswith(prefix):
                name = pname
                break
    if name is None:
        return permissive_schema(topic)
    return copy.deepcopy(SCHEMA_REGISTRY[name])


def validate_record(record: Any, topic_or_schema: str | dict[str, Any]) -> None:
    """Validate ``record`` against a topic's schema (or a schema dict) with ``jsonschema``.

    Raises:
        jsonschema.ValidationError: if the record does not match.
    """
    import jsonschema  # test-time dependency only

    schema = schema_for_topic(topic_or_schema) if isinstance(topic_or_schema, str) else topic_or_schema
    jsonschema.validate(record, schema, cls=jsonschema.Draft202012Validator)


_FOXGLOVE_TYPES = ("boolean", "string", "number", "integer", "object", "array")


def _infer(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float) or value is None:
        return {"type": "number"}  # None stands for a non-finite float
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, dict):
        return {"type": "object", "properties": {str(k): _infer(v) for k, v in value.items()}}
    if isinstance(value, (list, tuple)):
        return {"type": "array", "items": _infer(value[0]) if value else {"type": "number"}}
    return {"type": "string"}


def specialise_schema(schema: dict[str, Any], record: Any) -> dict[str, Any]:
    """``schema`` made explicit for ``record`` so that Foxglove's JSON-schema parser accepts it.

    Every object gets ``properties`` (maps keyed by agent/group/loss names get the record's keys,
    free-form objects get properties inferred from the record), a list of types becomes its first
    non-null type, and an array gets ``items``. Validation keywords (``required``,
    ``additionalProperties``, ...) are kept, so the result still validates the record.
    """
    out = dict(schema)
    typ = out.get("type")
    if isinstance(typ, list):
        non_null = [t for t in typ if t != "null"]
        typ = out["type"] = non_null[0] if non_null else "number"
    if typ is None:
        return {**_infer(record), **{k: v for k, v in out.items() if k not in ("properties", "items")}}
    if typ == "object":
        rec = record if isinstance(record, dict) else {}
        props = {k: specialise_schema(v, rec.get(k)) for k, v in out.get("properties", {}).items()}
        extra = out.get("additionalProperties", True)
        for k, v in rec.items():
            if k not in props and extra is not False:
                props[k] = specialise_schema(extra, v) if isinstance(extra, dict) else _infer(v)
        out["properties"] = props
    elif typ == "array":
        items = out.get("items")
        first = record[0] if isinstance(record, list) and record else None
        out["items"] = specialise_schema(items, first) if isinstance(items, dict) else _infer(first if first is not None else 0.0)
    return out
