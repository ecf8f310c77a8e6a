"""What every command line checks before its flow starts: where the artefacts go, the ``--set``
overrides, the root and the dataset. A bad value here is one line and an exit code, and no
Prefect server has started and nothing has been written."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from cabi_core.datasets import load_dataset
from cabi_core.datasets.registry import get_spec
from cabi_core.storage import objectstore
from flows.cli_types import writable_folder


def default_root() -> str:
    """``$CABI_ROOT``, else the user's data folder (``$XDG_DATA_HOME/cabi`` or ~/.local/share/cabi)."""
    if os.environ.get("CABI_ROOT"):
        return os.environ["CABI_ROOT"]
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return str(Path(base) / "cabi")


def check_root(root: str) -> str:
    """A local root must be a folder we can write (created if missing); an ``s3://`` root a
    bucket we can write (probed: raises one line naming the problem); other URLs are left to fsspec."""
    if "://" in root:
        return objectstore.check_root(root)
    path = Path(root).expanduser()
    try:
        writable_folder(path)
    except OSError as err:
        raise ValueError(f"artefact root {root!r} is not a writable folder: {err.strerror or err}") from None
    return str(path)


def check_dataset(task: str, dataset_dir: str | None, dataset_file: str | None) -> None:
    """Read the dataset with every check of its reader (raises the data layer's DatasetError)."""
    if get_spec(task).domain != "toy" or dataset_file is not None:
        load_dataset(task, dataset_dir=dataset_dir, file=dataset_file, progress=False)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        path, sep, value = item.partition("=")
        section, dot, key = path.partition(".")
        if not sep or not dot or not key:
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. dynamics.epochs=20")
        out.setdefault(section, {})[key] = json_or_text(value)
    return out


def json_or_text(value: str) -> Any:
    """A flag's value as JSON where it parses (``20``, ``[64, 64]``, ``true``), else the text itself."""
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value
