"""Message definitions (``ros2msg`` text with dependencies) for the MCAP schemas of a bag.

Definitions come from rosbags' Jazzy typestore; types it lacks are read from the ``.msg`` files of
the installed interface packages (``<prefix>/share/<pkg>/msg/<Type>.msg``).
"""

from __future__ import annotations

import os
import sys
from functools import cache
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError
from rosbags.typesys.store import Typestore

from topofold.bag.errors import BagError

SCHEMA_ENCODING = "ros2msg"
# Bounds the search for missing dependencies of a type found in .msg files.
_MAX_DEPENDENCY_ROUNDS = 64


@cache
def _typestore() -> Typestore:
    return get_typestore(Stores.ROS2_JAZZY)


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(p) / "share" for p in dict.fromkeys(prefixes)]


def _msg_file(msgtype: str) -> Path | None:
    pkg, kind, name = msgtype.split("/")
    for share in _share_dirs():
        candidate = share / pkg / kind / f"{name}.msg"
        if candidate.is_file():
            return candidate
    return None


def _missing_type(err: Exception, store: Typestore) -> str | None:
    """The type name an error of rosbags complains about, if it is not in ``store``."""
    for word in str(err).replace("'", " ").replace('"', " ").split():
        word = word.strip(".,:;()")
        if word.count("/") == 2 and word not in store.fielddefs:
            return word
    return None


def _register_from_files(store: Typestore, msgtype: str) -> None:
    path = _msg_file(msgtype)
    if path is None:
        raise BagError(f"no message definition for {msgtype}: not in the Jazzy typestore and no "
                       f".msg file under {', '.join(str(d) for d in _share_dirs())}")
    try:
        store.register(get_types_from_msg(path.read_text("utf-8"), msgtype))
    except (OSError, TypesysError) as err:
        raise BagError(f"cannot parse {path}: {err}") from err


@cache
def message_definition(msgtype: str) -> str:
    """The ``ros2msg`` text of ``pkg/msg/Type`` with its dependencies, as rosbag2 stores it."""
    if msgtype.count("/") != 2:
        raise BagError(f"message type {msgtype!r} is not of the form pkg/msg/Type")
    store = _typestore()
    for _ in range(_MAX_DEPENDENCY_ROUNDS):
        if msgtype not in store.fielddefs:
            _register_from_files(store, msgtype)
            continue
        try:
            text, _digest = store.generate_msgdef(msgtype, ros_version=2)
            return text
        except (KeyError, TypesysError) as err:
            missing = _missing_type(err, store)
            if missing is None:
                raise BagError(f"cannot build the definition of {msgtype}: {err}") from err
            _register_from_files(store, missing)
    raise BagError(f"cannot build the definition of {msgtype}: too many missing dependencies")


def type_description_hash(msgtype: str) -> str:
    """The ``RIHS01_...`` hash of a type, or '' when it cannot be computed."""
    try:
        message_definition(msgtype)
        return _typestore().hash_rihs01(msgtype)
    except (BagError, KeyError, TypesysError):
        return ""
