"""Launch profiles: YAML files in ``ros_ws/launch/<name>.yaml``, loaded into frozen dataclasses.

A profile::

    description: talker and listener on /chatter
    nodes:
      - name: talker                       # ROS node name (remapped with __node:=)
        module: topofold.nodes.demo_talker # run as `python -m MODULE`
        parameters: {rate_hz: 2.0}         # optional; nested maps become dotted names
        params_file: config/talker.yaml    # optional; relative to ros_ws/
        remappings: {chatter: /demo/chatter}  # optional
        respawn: false                     # restart whenever it exits
        respawn_delay_s: 1.0
        exit_shuts_down: false             # its clean exit stops the launch with 0
        env: {RCUTILS_LOGGING_SEVERITY: DEBUG}  # optional, added to the environment
    replay: {lockstep_on: /topofold/graph}  # optional: a profile that needs --bag, played
                                           # frame by frame (bag play --lockstep TOPIC)

Each node becomes ``python -m MODULE --ros-args -r __node:=NAME --params-file F -p k:=v ...
-r from:=to``. The params file comes before the ``-p`` rules because rcl applies them in order
and the later value wins: inline parameters and ``-p NODE.PARAM:=VALUE`` overrides beat the file,
as ``parameters=[file, {...}]`` does in launch_ros.
"""

from __future__ import annotations

import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import yaml

from topofold.launch.errors import LaunchError

PROFILE_SUFFIXES = (".yaml", ".yml")
# Names the launcher itself uses as output prefixes or for --record.
RESERVED_NODE_NAMES = frozenset({"launch"})
DEFAULT_RESPAWN_DELAY_S = 1.0

_NODE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_MODULE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_PARAM_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_OVERRIDE = re.compile(r"^(?P<node>[A-Za-z_][A-Za-z0-9_]*|\*)\.(?P<param>[^:=]+):=(?P<value>.*)$")
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

_PROFILE_KEYS = frozenset({"description", "nodes", "replay"})
_REPLAY_KEYS = frozenset({"lockstep_on"})
_NODE_KEYS = frozenset({"name", "module", "parameters", "params_file", "remappings", "respawn",
                        "respawn_delay_s", "exit_shuts_down", "env", "replaced_by_bag"})

# A ROS parameter value: a scalar or a homogeneous list of scalars.
ParamValue = bool | int | float | str | tuple[bool, ...] | tuple[int, ...] | tuple[float, ...] \
    | tuple[str, ...]


def _frozen(mapping: Mapping[str, Any] | None = None) -> Mapping[str, Any]:
    return MappingProxyType(dict(mapping or {}))


@dataclass(frozen=True)
class NodeSpec:
    """One node of a profile: what to run and how to supervise it."""

    name: str
    module: str
    parameters: Mapping[str, ParamValue] = field(default_factory=_frozen)
    params_file: Path | None = None  # absolute, resolved against ros_ws/
    remappings: Mapping[str, str] = field(default_factory=_frozen)
    respawn: bool = False
    respawn_delay_s: float = DEFAULT_RESPAWN_DELAY_S
    exit_shuts_down: bool = False
    env: Mapping[str, str] = field(default_factory=_frozen)
    replaced_by_bag: bool = False  # a sensor source that `topofold launch --bag` leaves out

    def __post_init__(self) -> None:
        if self.respawn_delay_s < 0.0 or not math.isfinite(self.respawn_delay_s):
            raise ValueError(f"respawn_delay_s must be a finite number >= 0, "
                             f"got {self.respawn_delay_s}")
        if self.respawn and self.exit_shuts_down:
            raise ValueError("respawn and exit_shuts_down exclude each other")


@dataclass(frozen=True)
class LaunchProfile:
    """A validated profile: its name (file stem), file, description and nodes in start order."""

    name: str
    path: Path
    description: str
    nodes: tuple[NodeSpec, ...]
    # a replay profile: it runs only with --bag, played in lockstep with this topic ("": none)
    replay_lockstep_on: str = ""

    def node(self, name: str) -> NodeSpec:
        """The node called ``name``; LaunchError naming the profile's nodes otherwise."""
        for spec in self.nodes:
            if spec.name == name:
                return spec
        raise LaunchError(f"node {name!r} is not in profile {self.name} ({self.path}); "
                          f"its nodes are: {', '.join(n.name for n in self.nodes)}")


def default_ros_ws() -> Path:
    """The ``ros_ws`` folder: ``$TOPOFOLD_ROS_WS``, else the checkout's, else ``./ros_ws``."""
    env = os.environ.get("TOPOFOLD_ROS_WS")
    if env:
        return Path(env).expanduser().resolve()
    checkout = Path(__file__).resolve().parents[2] / "ros_ws"
    if checkout.is_dir():
        return checkout
    return Path.cwd() / "ros_ws"


def profiles_dir(ros_ws: Path) -> Path:
    """Where named profiles live."""
    return ros_ws / "launch"


def find_profile(name_or_path: str, ros_ws: Path) -> Path:
    """The file of a profile given by name (``talk_listen``) or by path (``x/y.yaml``)."""
    looks_like_path = name_or_path.endswith(PROFILE_SUFFIXES) or os.sep in name_or_path
    if looks_like_path:
        path = Path(name_or_path).expanduser()
        if path.is_file():
            return path.resolve()
        if os.sep in name_or_path or not (profiles_dir(ros_ws) / name_or_path).is_file():
            raise LaunchError(f"profile file {path} does not exist")
        return profiles_dir(ros_ws) / name_or_path  # `talk_listen.yaml` names a profile too
    for suffix in PROFILE_SUFFIXES:
        path = profiles_dir(ros_ws) / f"{name_or_path}{suffix}"
        if path.is_file():
            return path
    names = [p.stem for p in list_profile_files(ros_ws)]
    known = ", ".join(names) if names else "none"
    raise LaunchError(f"no profile named {name_or_path!r} in {profiles_dir(ros_ws)} "
                      f"(available: {known}; `topofold launch --list` describes them)")


def list_profile_files(ros_ws: Path) -> list[Path]:
    """The profile files of ``ros_ws/launch``, sorted by name."""
    folder = profiles_dir(ros_ws)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in PROFILE_SUFFIXES)


def load_profile(name_or_path: str, ros_ws: Path | None = None) -> LaunchProfile:
    """Load and validate a profile; LaunchError naming the file and the key on any problem."""
    ros_ws = default_ros_ws() if ros_ws is None else ros_ws
    path = find_profile(name_or_path, ros_ws)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise LaunchError(f"{path}: cannot read the profile ({err})") from err
    except yaml.YAMLError as err:
        raise LaunchError(f"{path}: not valid YAML: {err}") from err
    return parse_profile(data, path, ros_ws)


def parse_profile(data: Any, path: Path, ros_ws: Path) -> LaunchProfile:
    """Validate the YAML content ``data`` of the profile file ``path``."""
    where = str(path)
    if not isinstance(data, dict):
        raise LaunchError(f"{where}: a profile is a mapping with keys 'description' and "
                          f"'nodes', got {_kind(data)}")
    _check_keys(data, _PROFILE_KEYS, where)
    if "description" not in data:
        raise LaunchError(f"{where}: missing key 'description' (one line saying what runs)")
    description = data["description"]
    if not isinstance(description, str):
        raise LaunchError(f"{where}: key 'description' must be a string, got {_kind(description)}")
    nodes_data = data.get("nodes")
    if not isinstance(nodes_data, list) or not nodes_data:
        raise LaunchError(f"{where}: key 'nodes' must be a non-empty list of nodes, "
                          f"got {_kind(nodes_data)}")
    nodes: list[NodeSpec] = []
    for index, node_data in enumerate(nodes_data):
        node = _parse_node(node_data, f"{where}: nodes[{index}]", ros_ws)
        if any(n.name == node.name for n in nodes):
            raise LaunchError(f"{where}: nodes[{index}]: key 'name': node name {node.name!r} "
                              f"is used twice")
        nodes.append(node)
    replay = data.get("replay", {})
    if not isinstance(replay, dict):
        raise LaunchError(f"{where}: key 'replay' must be a mapping, got {_kind(replay)}")
    _check_keys(replay, _REPLAY_KEYS, f"{where}: replay")
    lockstep_on = replay.get("lockstep_on", "")
    if not isinstance(lockstep_on, str) or (lockstep_on and not lockstep_on.startswith("/")):
        raise LaunchError(f"{where}: replay: key 'lockstep_on' must be an absolute topic "
                          f"name, got {lockstep_on!r}")
    return LaunchProfile(name=path.stem, path=path, description=description.strip(),
                         nodes=tuple(nodes), replay_lockstep_on=lockstep_on)


def _parse_node(data: Any, where: str, ros_ws: Path) -> NodeSpec:
    if not isinstance(data, dict):
        raise LaunchError(f"{where}: a node is a mapping with at least 'name' and 'module', "
                          f"got {_kind(data)}")
    name = data.get("name")
    if not isinstance(name, str) or not _NODE_NAME.match(name):
        raise LaunchError(f"{where}: key 'name' must be a ROS node name (letters, digits, "
                          f"underscores; not starting with a digit), got {name!r}")
    if name in RESERVED_NODE_NAMES:
        raise LaunchError(f"{where}: key 'name': {name!r} is reserved for the launcher's output")
    where = f"{where} ({name})"
    _check_keys(data, _NODE_KEYS, where)
    module = data.get("module")
    if not isinstance(module, str) or not _MODULE.match(module):
        raise LaunchError(f"{where}: key 'module' must be a dotted Python module name "
                          f"(run as `python -m MODULE`), got {module!r}")
    parameters = _parse_parameters(data.get("parameters", {}), f"{where}: key 'parameters'")
    remappings = _parse_str_map(data.get("remappings", {}), f"{where}: key 'remappings'")
    env = _parse_env(data.get("env", {}), f"{where}: key 'env'")
    respawn = _parse_bool(data, "respawn", False, where)
    exit_shuts_down = _parse_bool(data, "exit_shuts_down", False, where)
    replaced_by_bag = _parse_bool(data, "replaced_by_bag", False, where)
    delay = data.get("respawn_delay_s", DEFAULT_RESPAWN_DELAY_S)
    if isinstance(delay, bool) or not isinstance(delay, int | float) \
            or not math.isfinite(delay) or delay < 0:
        raise LaunchError(f"{where}: key 'respawn_delay_s' must be a number of seconds >= 0, "
                          f"got {delay!r}")
    if respawn and exit_shuts_down:
        raise LaunchError(f"{where}: keys 'respawn' and 'exit_shuts_down' exclude each other "
                          f"(a respawning node never ends the launch)")
    params_file = None
    if "params_file" in data:
        raw = data["params_file"]
        if not isinstance(raw, str) or not raw:
            raise LaunchError(f"{where}: key 'params_file' must be a path relative to "
                              f"{ros_ws}, got {raw!r}")
        params_file = (ros_ws / raw).resolve()
        if not params_file.is_file():
            raise LaunchError(f"{where}: key 'params_file': {params_file} does not exist")
    return NodeSpec(name=name, module=module, parameters=_frozen(parameters),
                    params_file=params_file, remappings=_frozen(remappings),
                    respawn=respawn, respawn_delay_s=float(delay),
                    exit_shuts_down=exit_shuts_down, env=_frozen(env),
                    replaced_by_bag=replaced_by_bag)


def _check_keys(data: dict[Any, Any], allowed: frozenset[str], where: str) -> None:
    unknown = [k for k in data if k not in allowed]
    if unknown:
        raise LaunchError(f"{where}: unknown key {unknown[0]!r} "
                          f"(allowed: {', '.join(sorted(allowed))})")


def _parse_bool(data: dict[str, Any], key: str, default: bool, where: str) -> bool:
    value = data.get(key, default)
    if not isinstance(value, bool):
        raise LaunchError(f"{where}: key {key!r} must be true or false, got {value!r}")
    return value


def _parse_str_map(data: Any, where: str) -> dict[str, str]:
    if not isinstance(data, dict):
        raise LaunchError(f"{where} must be a mapping of from: to, got {_kind(data)}")
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str) or not isinstance(value, str) or not key or not value:
            raise LaunchError(f"{where}: {key!r}: {value!r} must map a name to a name")
        out[key] = value
    return out


def _parse_env(data: Any, where: str) -> dict[str, str]:
    if not isinstance(data, dict):
        raise LaunchError(f"{where} must be a mapping of NAME: value, got {_kind(data)}")
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str) or not _ENV_NAME.match(key):
            raise LaunchError(f"{where}: {key!r} is not an environment variable name")
        if isinstance(value, dict | list) or value is None:
            raise LaunchError(f"{where}: {key}: the value must be a string or number, "
                              f"got {_kind(value)}")
        out[key] = render_param_value(value) if isinstance(value, bool) else str(value)
    return out


def _parse_parameters(data: Any, where: str, prefix: str = "") -> dict[str, ParamValue]:
    """Parameters by full name; nested mappings become dotted names as in a params file."""
    if not isinstance(data, dict):
        raise LaunchError(f"{where} must be a mapping of name: value, got {_kind(data)}")
    out: dict[str, ParamValue] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if not isinstance(key, str) or not _PARAM_NAME.match(name):
            hint = " (YAML reads unquoted yes/no/on/off as booleans: quote it)" \
                if isinstance(key, bool) else ""
            raise LaunchError(f"{where}: {name!r} is not a ROS parameter name{hint}")
        if isinstance(value, dict):
            out.update(_parse_parameters(value, where, prefix=f"{name}."))
        else:
            out[name] = check_param_value(value, f"{where}: {name}")
    return out


def check_param_value(value: Any, where: str) -> ParamValue:
    """``value`` as a ROS parameter value (lists become tuples); LaunchError if it cannot be."""
    if isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list | tuple):
        if not value:
            raise LaunchError(f"{where}: an empty list has no ROS parameter type")
        kinds = {_scalar_kind(v) for v in value}
        if None in kinds or len(kinds) != 1:
            raise LaunchError(f"{where}: a list parameter holds values of one type (bool, int, "
                              f"float or string), got {value!r}")
        return tuple(value)
    raise LaunchError(f"{where}: a parameter is a bool, int, float, string or a list of one of "
                      f"them, got {_kind(value)}")


def _scalar_kind(value: Any) -> type | None:
    for kind in (bool, int, float, str):  # bool before int: True is an int
        if isinstance(value, kind):
            return kind
    return None


def _kind(value: Any) -> str:
    return "nothing" if value is None else f"{type(value).__name__} {value!r}"


def render_param_value(value: ParamValue) -> str:
    """``value`` as the YAML literal rcl parses in ``-p name:=VALUE``.

    Bools are ``true``/``false``, lists flow YAML (``[1, 2]``), strings that YAML would read as
    something else (``'true'``, ``'1.5'``, ``'a: b'``) are single-quoted.
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return ".nan"
        if math.isinf(value):
            return ".inf" if value > 0 else "-.inf"
        return repr(value)
    if isinstance(value, str):
        return value if _is_plain_string(value) else _quoted(value)
    items = [_quoted(v) if isinstance(v, str) else render_param_value(v) for v in value]
    return f"[{', '.join(items)}]"


def _is_plain_string(text: str) -> bool:
    if not text or text != text.strip() or any(c in text for c in ",[]{}#&*!|>'\"%@`"):
        return False
    try:
        return yaml.safe_load(text) == text
    except yaml.YAMLError:
        return False


def _quoted(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def parse_override(text: str) -> tuple[str, str, ParamValue]:
    """``NODE.PARAM:=VALUE`` as (node, param, value); VALUE is read as YAML, like ros2 does."""
    match = _OVERRIDE.match(text)
    if not match or not _PARAM_NAME.match(match["param"]):
        raise LaunchError(f"-p {text!r}: expected NODE.PARAM:=VALUE, e.g. talker.rate_hz:=20")
    raw = match["value"]
    try:
        value = yaml.safe_load(raw) if raw else ""
    except yaml.YAMLError as err:
        raise LaunchError(f"-p {text!r}: VALUE is not a YAML literal ({err})") from err
    return match["node"], match["param"], check_param_value(value, f"-p {text!r}")


def with_overrides(profile: LaunchProfile, overrides: Sequence[str]) -> LaunchProfile:
    """A copy of ``profile`` with ``NODE.PARAM:=VALUE`` overrides set (later ones win).
    ``*.PARAM:=VALUE`` sets PARAM on every node whose profile entry names it (e.g. one
    camera calibration for the bridge, the extractor and the tracker)."""
    nodes = {spec.name: spec for spec in profile.nodes}
    for text in overrides:
        node_name, param, value = parse_override(text)
        if node_name == "*":
            named = [name for name, spec in nodes.items() if param in spec.parameters]
            if not named:
                raise LaunchError(f"-p {text}: no node of profile {profile.name} names the "
                                  f"parameter {param!r}; give NODE.{param}:=VALUE instead")
            for name in named:
                nodes[name] = replace(nodes[name], parameters=_frozen(
                    {**nodes[name].parameters, param: value}))
            continue
        spec = nodes.get(node_name)
        if spec is None:
            raise LaunchError(f"-p {text}: node {node_name!r} is not in profile {profile.name} "
                              f"({profile.path}); its nodes are: {', '.join(nodes)}")
        nodes[node_name] = replace(spec, parameters=_frozen({**spec.parameters, param: value}))
    return replace(profile, nodes=tuple(nodes.values()))


def with_profiles(profile: LaunchProfile, extras: Sequence[LaunchProfile]) -> LaunchProfile:
    """``profile`` with the nodes of ``extras`` started after its own (``launch --with``): a
    node name may appear once, and a replay profile is not one to add."""
    nodes = list(profile.nodes)
    for extra in extras:
        if extra.replay_lockstep_on:
            raise LaunchError(f"--with {extra.name}: a replay profile runs on its own, with "
                              f"--bag")
        for spec in extra.nodes:
            if any(n.name == spec.name for n in nodes):
                raise LaunchError(f"--with {extra.name} ({extra.path}): a node named "
                                  f"{spec.name!r} is already in the launch")
            nodes.append(spec)
    return replace(profile, nodes=tuple(nodes))


def node_command(spec: NodeSpec, python: str = sys.executable) -> tuple[str, ...]:
    """The argv that runs ``spec``: ``python -m MODULE --ros-args ...``."""
    argv = [python, "-m", spec.module, "--ros-args", "-r", f"__node:={spec.name}"]
    if spec.params_file is not None:
        argv += ["--params-file", str(spec.params_file)]
    for name, value in spec.parameters.items():
        argv += ["-p", f"{name}:={render_param_value(value)}"]
    for source, target in spec.remappings.items():
        argv += ["-r", f"{source}:={target}"]
    return tuple(argv)
