"""Reading the small YAML files the commands write (a robot base, touches): one place for the
error a person sees when a file is missing or not YAML."""

from __future__ import annotations

from pathlib import Path

import yaml

from topofold.errors import TopofoldError


def read_yaml_mapping(path: str | Path, error: type[TopofoldError], what: str) -> dict:
    """The YAML mapping in ``path`` ({} for a document that is not a mapping: the caller's
    own key checks then say what is missing); ``error`` naming ``what`` if it cannot be read."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise error(f"cannot read the {what} {path}: {err}") from err
    return doc if isinstance(doc, dict) else {}
