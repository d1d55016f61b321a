"""encode / decode of TopoFold messages as JSON, validated against the schemas.

``decode`` raises :class:`DecodeError` and nothing else for any payload: bad UTF-8 or JSON,
NaN or infinite numbers, an unknown schema or version, schema violations and broken invariants
(edges naming unknown nodes, inconsistent region membership, ...).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from functools import cache
from importlib import resources
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

import jsonschema_rs

from msgs_json.errors import DecodeError, EncodeError
from msgs_json.types import MESSAGE_TYPES, Message

M = TypeVar("M", bound=Message)

SCHEMA_DIR = "schemas"
_BY_SCHEMA: dict[str, type[Message]] = {t.SCHEMA: t for t in MESSAGE_TYPES}


def schema_file_name(msg_type: type[Message]) -> str:
    """``TopoGraph.v1.json`` for TopoGraph version 1."""
    return f"{msg_type.SCHEMA.split('/')[-1]}.v{msg_type.VERSION}.json"


def load_schema(name: str) -> dict[str, Any]:
    """The JSON Schema document ``name`` (a file of msgs_json/schemas)."""
    text = resources.files("msgs_json").joinpath(SCHEMA_DIR, name).read_text("utf-8")
    return json.loads(text)


def schema_documents() -> dict[str, dict[str, Any]]:
    """Every schema document of msgs_json/schemas, keyed by file name."""
    docs = {}
    for entry in resources.files("msgs_json").joinpath(SCHEMA_DIR).iterdir():
        if entry.name.endswith(".json"):
            docs[entry.name] = json.loads(entry.read_text("utf-8"))
    return docs


def bundled_schema(schema: str) -> dict[str, Any]:
    """The JSON Schema of the message ``schema`` (``topofold/TopoGraph``) as one document:
    each other schema document it refers to (``common.v1.json``, ``TopoGraph.v1.json``) is
    copied whole into its ``$defs`` (as ``doc_common_v1``) and every reference rewritten to
    point inside, for tools that resolve no reference to another document (Foxglove reads a
    channel's schema this way)."""
    if schema not in _BY_SCHEMA:
        raise DecodeError(f"unknown schema {schema!r}; known: {sorted(_BY_SCHEMA)}")
    root = schema_file_name(_BY_SCHEMA[schema])
    docs = schema_documents()
    embedded: dict[str, Any] = {}

    def key(name: str) -> str:
        return "doc_" + name.removesuffix(".json").replace(".", "_")

    def rewrite(value: Any, current: str) -> Any:
        if isinstance(value, list):
            return [rewrite(v, current) for v in value]
        if not isinstance(value, dict):
            return value
        out = {}
        for k, v in value.items():
            if k == "$ref" and isinstance(v, str):
                name, _, pointer = v.partition("#")
                target = name or current
                if target != root:
                    embed(target)
                    pointer = f"/$defs/{key(target)}{pointer}"
                out[k] = "#" + pointer
            else:
                out[k] = rewrite(v, current)
        return out

    def embed(name: str) -> None:
        if key(name) in embedded:
            return
        embedded[key(name)] = None  # a document that refers back to one being embedded
        doc = {k: v for k, v in docs[name].items() if k not in ("$id", "$schema")}
        embedded[key(name)] = rewrite(doc, name)

    out = rewrite(docs[root], root)
    out.pop("$id", None)
    out.setdefault("$defs", {}).update(embedded)
    return out


@cache
def _registry() -> jsonschema_rs.Registry:
    return jsonschema_rs.Registry([(doc["$id"], doc) for doc in schema_documents().values()])


@cache
def _validator(msg_type: type[Message]) -> jsonschema_rs.Validator:
    # jsonschema-rs: ~10 us per 12-node graph where the pure-Python jsonschema took ~8 ms,
    # which matters on the 30 Hz path.
    schema = load_schema(schema_file_name(msg_type))
    return jsonschema_rs.validator_for(schema, registry=_registry())


# --- dataclass <-> plain JSON values ------------------------------------------------------


def to_dict(msg: Message) -> dict[str, Any]:
    """The JSON object of ``msg`` (schema and version first)."""
    body = {"schema": msg.SCHEMA, "version": msg.VERSION}
    body.update(_to_plain(msg))
    return body


def _to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_to_plain(v) for v in value]
    if isinstance(value, float | int | str | bool) or value is None:
        return value
    # numpy scalars and the like: take their Python value.
    if hasattr(value, "item"):
        return value.item()
    raise EncodeError(f"cannot encode a value of type {type(value).__name__}: {value!r}")


@cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _build(tp: Any, value: Any) -> Any:
    """Convert a schema-valid JSON value to the Python type ``tp``."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        (inner,) = [a for a in get_args(tp) if a is not type(None)]
        return _build(inner, value)
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v) for v in value)
        return tuple(_build(a, v) for a, v in zip(args, value, strict=True))
    if dataclasses.is_dataclass(tp):
        hints = _hints(tp)
        return tp(**{f.name: _build(hints[f.name], value[f.name])
                     for f in dataclasses.fields(tp)})
    if tp is float:
        return float(value)
    return value


def from_dict(msg_type: type[M], body: dict[str, Any]) -> M:
    """Build ``msg_type`` from a JSON object that has passed schema validation."""
    return _build(msg_type, body)


# --- JSON text ----------------------------------------------------------------------------


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {text} overflows to {value}")
    return value


def validate_dict(msg_type: type[Message], body: dict[str, Any]) -> list[str]:
    """Every schema error of ``body`` as ``path: message``; empty when valid."""
    validator = _validator(msg_type)
    if validator.is_valid(body):
        return []
    return [f"{'.'.join(str(p) for p in e.instance_path) or '<root>'}: {e.message}"
            for e in validator.iter_errors(body)]


def encode(msg: Message, *, indent: int | None = None) -> str:
    """JSON text of ``msg``; raises EncodeError if it breaks its schema or invariants."""
    try:
        body = to_dict(msg)
        text = json.dumps(body, allow_nan=False, indent=indent,
                          separators=None if indent else (",", ":"))
    except ValueError as err:
        raise EncodeError(f"{msg.SCHEMA}: {err}") from err
    problems = validate_dict(type(msg), body) or msg.invariant_errors()
    if problems:
        raise EncodeError(f"{msg.SCHEMA} seq {msg.seq} is invalid: " + "; ".join(problems[:5]))
    return text


def decode(payload: str | bytes, expected: type[M] | None = None) -> M:
    """Parse, validate and build a message; ``expected`` restricts the accepted type.

    Raises DecodeError, naming what is wrong, for any invalid payload.
    """
    msg_type, body = _checked_body(payload, expected)
    msg = from_dict(msg_type, body)
    problems = msg.invariant_errors()
    if problems:
        raise DecodeError(f"{msg_type.SCHEMA} seq {msg.seq} is inconsistent: "
                          + "; ".join(problems[:5]))
    return msg


def check(payload: str | bytes) -> type[Message]:
    """The message type of a payload that parses and passes its schema, without building the
    message: for a tool that forwards payloads, not one that reads them (a 10 kB corrected
    graph of a fold run: 0.26 ms here, against 1.17 ms for :func:`decode`). DecodeError as
    :func:`decode` says it; the invariants across fields (edges naming nodes) are decode's."""
    return _checked_body(payload, None)[0]


def _checked_body(payload: str | bytes, expected: type[M] | None
                  ) -> tuple[type[Message], dict[str, Any]]:
    """(message type, JSON body) of a payload that parses and passes its schema."""
    try:
        text = payload.decode("utf-8") if isinstance(payload, bytes | bytearray) else payload
        body = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except (UnicodeDecodeError, ValueError, RecursionError, TypeError) as err:
        raise DecodeError(f"not valid JSON: {err}") from err
    if not isinstance(body, dict):
        raise DecodeError(f"expected a JSON object, got {type(body).__name__}")
    schema = body.get("schema")
    msg_type = _BY_SCHEMA.get(schema) if isinstance(schema, str) else None
    if msg_type is None:
        raise DecodeError(f"unknown schema {schema!r}; known: {sorted(_BY_SCHEMA)}")
    if expected is not None and msg_type is not expected:
        raise DecodeError(f"expected {expected.SCHEMA}, got {schema}")
    version = body.get("version")
    if version != msg_type.VERSION or isinstance(version, bool):
        raise DecodeError(f"{schema} version {version!r} is not supported "
                          f"(this build reads version {msg_type.VERSION})")
    try:
        problems = validate_dict(msg_type, body)
    except RecursionError as err:
        raise DecodeError(f"{schema}: payload nested too deeply") from err
    if problems:
        raise DecodeError(f"{schema} fails its schema: " + "; ".join(problems[:5]))
    return msg_type, body
