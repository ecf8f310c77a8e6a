"""What a stack reachable from other machines must have before it starts.

On 127.0.0.1 only this machine's users reach the stack. Published beyond it (``stack up --host``
on another address, or ``CABI_PUBLISH_ADDRESS``), anyone on that network could run flows on the
workers, so the stack then requires:

- Prefect's basic authentication: ``PREFECT_SERVER_API_AUTH_STRING`` (``user:password``) on the
  server; every client and worker sends it as ``PREFECT_API_AUTH_STRING``. The server answers
  401 to an HTTP request without it (its health and readiness probes excepted) and closes a
  websocket (events, logs) whose first message does not carry it;
- no default or empty password on what the stack reaches with one: the database of
  ``--database-url`` and the object store of an ``s3://`` ``CABI_ROOT``.

A refusal is one line naming the variable, and nothing has started.
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Mapping
from urllib.parse import urlsplit

SERVER_AUTH = "PREFECT_SERVER_API_AUTH_STRING"
CLIENT_AUTH = "PREFECT_API_AUTH_STRING"
# passwords that ship as defaults (ours in docker-compose.yml, PostgreSQL's and MinIO's images')
DEFAULT_PASSWORDS = frozenset({"", "prefect", "postgres", "password", "admin", "cabi-secret", "minioadmin"})


class ExposureError(RuntimeError):
    """A published stack without what protects it: one line naming the setting."""


def is_loopback(address: str) -> bool:
    if address == "localhost":
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:  # a host name: reachable from wherever it resolves
        return False


def published_address(host: str, environ: Mapping[str, str] = os.environ) -> str | None:
    """The non-loopback address the stack is reachable on, if any: the server's ``host`` or the
    compose-style ``CABI_PUBLISH_ADDRESS``."""
    for address in (host, environ.get("CABI_PUBLISH_ADDRESS", "")):
        if address and not is_loopback(address):
            return address
    return None


def check_exposure(address: str, database_url: str | None, environ: Mapping[str, str] = os.environ) -> str:
    """Refuse a stack published on ``address`` that lacks an auth string or uses a default
    password (:class:`ExposureError`); returns the auth string."""
    auth = environ.get(SERVER_AUTH, "")
    user, _, secret = auth.partition(":")
    if not user or secret in DEFAULT_PASSWORDS:
        raise ExposureError(
            f"the stack would be reachable on {address}: set {SERVER_AUTH}=user:password (a password of your own) "
            f"first; every worker and command then needs {CLIENT_AUTH} set to the same string"
        )
    if database_url is not None and (urlsplit(database_url).password or "") in DEFAULT_PASSWORDS:
        raise ExposureError(
            f"the stack would be reachable on {address}: --database-url has a default or empty password"
        )
    root = environ.get("CABI_ROOT", "")
    if root.startswith("s3://") and environ.get("AWS_SECRET_ACCESS_KEY", "") in DEFAULT_PASSWORDS:
        raise ExposureError(
            f"the stack would be reachable on {address} with CABI_ROOT={root}: "
            "AWS_SECRET_ACCESS_KEY is empty or a default; give the object store a secret of your own"
        )
    return auth
