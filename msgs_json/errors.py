"""Errors of msgs_json: every failure to decode is one DecodeError."""


class MessageError(Exception):
    """Base of every msgs_json error."""


class DecodeError(MessageError):
    """A payload is not a valid TopoFold message (bad JSON, schema, version or content)."""


class EncodeError(MessageError):
    """A message object does not satisfy its own schema or invariants."""
