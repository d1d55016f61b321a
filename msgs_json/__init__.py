"""msgs_json: TopoFold's message contracts (JSON Schemas, dataclasses and a validating codec).

Imports nothing of ours. Payloads travel as JSON text in std_msgs/String.
"""

from msgs_json.codec import bundled_schema, check, decode, encode, from_dict, load_schema, to_dict
from msgs_json.errors import DecodeError, EncodeError, MessageError
from msgs_json.types import (
    MESSAGE_TYPES,
    NODE_TYPES,
    DeformationJacobian,
    ExtractionStatus,
    FoldStatus,
    GarmentTruth,
    GraphEdge,
    GraphNode,
    Keypoint,
    KeypointSet,
    Message,
    NodeTrack,
    NodeTracks,
    Region,
    RobotAction,
    TopoGraph,
)

__all__ = [
    "MESSAGE_TYPES", "NODE_TYPES", "DecodeError", "DeformationJacobian", "EncodeError",
    "ExtractionStatus", "FoldStatus", "GarmentTruth", "GraphEdge", "GraphNode", "Keypoint",
    "KeypointSet", "Message", "MessageError", "NodeTrack", "NodeTracks", "Region",
    "RobotAction", "TopoGraph", "bundled_schema", "check", "decode", "encode", "from_dict",
    "load_schema", "to_dict",
]
