"""JSON Schemas and JSON serialisation for the message dataclasses of `autopilot.msgs`.

The field annotations of a message are its log schema (DESIGN.md, "MCAP log (contract)"):

    float -> number or null        int -> integer        bool -> boolean        str -> string
    tuple[float, float, float] -> array of 3 numbers-or-null (Vec3; Vec4 has 4)
    tuple[float, ...] / list[float] -> array of numbers-or-null, any length
    a dataclass (e.g. MissionItem) -> object of its fields, by the same rules
    X | None -> X's schema, also allowing null

JSON has no NaN or infinity, so `to_json_bytes` writes a non-finite float as `null`; the schemas
allow `null` wherever a float may appear so that such messages still validate.
"""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
from typing import Any

import orjson

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

_FLOAT = {"type": ["number", "null"]}
_SCALARS: dict[Any, dict[str, Any]] = {
    float: _FLOAT,
    int: {"type": "integer"},
    bool: {"type": "boolean"},
    str: {"type": "string"},
}


def _type_schema(tp: Any, where: str) -> dict[str, Any]:
    if tp in _SCALARS:  # checked before origins: bool is an int subclass but has its own entry
        # deep copy: a shallow one would share _FLOAT's "type" list with every schema returned
        return copy.deepcopy(_SCALARS[tp])
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _type_schema(args[0], where)}
        if not args:
            raise TypeError(f"{where}: bare tuple annotation; use tuple[float, ...] or a fixed tuple")
        items = [_type_schema(a, where) for a in args]
        schema: dict[str, Any] = {"type": "array"}
        if all(i == items[0] for i in items):
            schema["items"] = items[0]
        else:
            schema["prefixItems"] = items
            schema["items"] = False
        schema["minItems"] = schema["maxItems"] = len(args)
        return schema
    if origin is list:
        return {"type": "array", "items": _type_schema(args[0], where)}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _object_schema(tp)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and len(args) == 2:
            inner = _type_schema(rest[0], where)
            kinds = inner["type"] if isinstance(inner["type"], list) else [inner["type"]]
            if "null" not in kinds:
                inner["type"] = [*kinds, "null"]
            return inner
    raise TypeError(
        f"{where}: annotation {tp!r} has no log schema (use float, int, bool, str, "
        "tuples/lists of those, or X | None)"
    )


def json_schema(cls: type) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a message dataclass, derived from its field annotations.

    Returns a new dict on every call. Raises TypeError for a non-dataclass or an unsupported field.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass type")
    return {"$schema": JSON_SCHEMA_DIALECT, **_object_schema(cls)}


def _object_schema(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    names = _field_names(cls)
    return {
        "title": cls.__name__,
        "type": "object",
        "properties": {n: _type_schema(hints[n], f"{cls.__name__}.{n}") for n in names},
        "required": list(names),
        "additionalProperties": False,
    }


_FIELDS: dict[type, tuple[str, ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        if not dataclasses.is_dataclass(cls):
            raise TypeError(f"{cls.__name__} is not a message dataclass")
        names = _FIELDS[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return names


# --- serialisation (hot path) ----------------------------------------------------------------

_dumps = orjson.dumps


def _default(obj: Any) -> Any:
    """orjson's fallback for what it does not know (not hot path): anything with tolist()."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def to_json_bytes(msg: Any) -> bytes:
    """Compact JSON of a message dataclass instance; NaN and +-inf become null.

    orjson (Rust) encodes dataclasses, nested ones and numpy arrays itself, five times faster than
    the standard library, and writes non-finite floats as null; floats are written in their
    shortest round-trip form, so a reader gets back the very same doubles.

    Without options first: the messages hold plain numbers, and passing the options costs a sixth
    of an encoding. orjson raises on what only they handle (numpy arrays and scalars other than
    float64, objects with tolist()) and encodes everything else the same either way."""
    try:
        return _dumps(msg)
    except TypeError:
        return _dumps(msg, default=_default, option=orjson.OPT_SERIALIZE_NUMPY)
