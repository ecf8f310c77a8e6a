"""The local stack's record (``<state>/stack.json``): which processes it started, read by the
stack itself and by a command line that wants to know whether a stack it could use is up.

Kept apart from :mod:`deployments.stack`, which registers the flows and so sits above them: a
flow's command line reads the record without importing the stack.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cabi_core.processes import process_identity

#: the stack's state folder when none is given: ``.cabi-stack`` at the repository's root
DEFAULT_STATE = Path(__file__).resolve().parents[1] / ".cabi-stack"


def read_stack(state: Path = DEFAULT_STATE) -> dict[str, Any]:
    path = state / "stack.json"
    return json.loads(path.read_text()) if path.exists() else {}


def owned(state: Path, record: dict[str, Any], name: str) -> bool:
    """Whether ``record``'s process ``name`` still runs as the one this stack started."""
    pid = record.get("pids", {}).get(name)
    now = process_identity(int(pid)) if pid is not None else None
    if now is None:
        return False
    known = record.get("processes", {}).get(name)
    if known is not None:
        return all(known.get(k) == now[k] for k in ("cmdline", "start_ticks", "boot_id"))
    return _started_by(state, record, name, now)


def _started_by(state: Path, record: dict[str, Any], name: str, now: dict[str, Any]) -> bool:
    """For records written before identities were kept: the command this stack runs for ``name``
    and this state folder's PREFECT_HOME in the process's environment."""
    cmd = " ".join(now["cmdline"])
    if name == "server":
        role = "prefect server start" in cmd and f"--port {record.get('port')}" in cmd
    else:
        role = "prefect worker start" in cmd and f"--name cabi-{name}" in cmd
    try:
        environ = Path(f"/proc/{now['pid']}/environ").read_bytes().split(b"\0")
    except OSError:
        return False
    return role and f"PREFECT_HOME={state / 'prefect-home'}".encode() in environ
