"""Which Prefect server a command-line flow talks to, said in one line before it starts.

With ``PREFECT_API_URL`` set (a stack is up: ``python -m deployments.stack up``) the flow runs
there and shows on its dashboard; that server must answer, or the command stops with one line
instead of Prefect's minute of retries. Without it Prefect starts a temporary server for the one
command (10 to 80 s on a loaded machine), which is worth saying, and so is a local stack that is up
but not exported.
"""

from __future__ import annotations

import urllib.error
import urllib.request

from prefect.settings import get_current_settings

from deployments import stack


class ServerUnreachable(RuntimeError):
    """PREFECT_API_URL names a server that does not answer."""


def configured_api_url() -> str | None:
    """``PREFECT_API_URL`` as Prefect resolves it (environment, then the active profile)."""
    url = get_current_settings().api.url
    return str(url).rstrip("/") if url else None


def answers(api_url: str, timeout: float = 5.0) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=timeout) as resp:
            return resp.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def _local_stack_url() -> str | None:
    """The API of this checkout's default stack (``.cabi-stack``) when its server still runs."""
    record = stack.read_stack(stack.DEFAULT_STATE)
    if not record or not stack.owned(stack.DEFAULT_STATE, record, "server"):
        return None
    return record.get("api_url")


def which_server() -> str:
    """One line on where this command's runs go; raises :class:`ServerUnreachable`."""
    url = configured_api_url()
    if url:
        if not answers(url):
            raise ServerUnreachable(
                f"PREFECT_API_URL={url} does not answer; start the stack "
                "(python -m deployments.stack up) or unset PREFECT_API_URL"
            )
        return f"Prefect server: {url} (PREFECT_API_URL)"
    line = "PREFECT_API_URL is not set: starting a temporary Prefect server for this command (10-80 s)"
    stack_url = _local_stack_url()
    if stack_url:
        line += f"; a stack is up, to use it: export PREFECT_API_URL={stack_url}"
    return line
