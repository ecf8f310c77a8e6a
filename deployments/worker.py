"""A worker for a stack on another machine: the API checked first, then Prefect's own worker.

    PREFECT_API_URL=http://HOST:4200/api PREFECT_API_AUTH_STRING=user:password \\
        python -m deployments.worker [--pool cabi] [--limit N] [--name NAME]

Prefect's worker, started against a server it cannot use (unreachable, or one that requires an
auth string this shell does not send), retries and logs tracebacks; this asks the API once and
says in one line what is wrong (exit 1), and otherwise becomes ``prefect worker start`` (the
same process: ``exec``), with the heartbeats the stack's own workers send.
"""

from __future__ import annotations

import argparse
import base64
import os
import sys
import urllib.error
import urllib.request

from deployments.publish import CLIENT_AUTH
from deployments.register import POOL

HEARTBEAT_SECONDS = "30"


def api_problem(api_url: str, auth: str | None, timeout: float = 10.0) -> str | None:
    """None when ``api_url`` answers an authenticated request; else what is wrong, in a line."""
    request = urllib.request.Request(f"{api_url.rstrip('/')}/admin/version")
    if auth:
        request.add_header("Authorization", "Basic " + base64.b64encode(auth.encode()).decode())
    try:
        with urllib.request.urlopen(request, timeout=timeout):
            return None
    except urllib.error.HTTPError as err:
        if err.code == 401:
            said = "a wrong" if auth else "no"
            return f"the Prefect API at {api_url} refused this worker ({said} auth string): set {CLIENT_AUTH}"
        return f"the Prefect API at {api_url} answered {err.code}"
    except (urllib.error.URLError, OSError) as err:
        return f"the Prefect API at {api_url} does not answer ({getattr(err, 'reason', err)})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.worker", description=__doc__.split("\n\n")[0])
    p.add_argument("--pool", default=POOL)
    p.add_argument("--limit", type=int, default=(os.cpu_count() or 1) + 1)
    p.add_argument("--name", help="the worker's name (default: Prefect's)")
    a = p.parse_args(argv)
    api_url = os.environ.get("PREFECT_API_URL")
    if not api_url:
        print("error: set PREFECT_API_URL to the stack's API (http://HOST:4200/api)", file=sys.stderr)
        return 1
    problem = api_problem(api_url, os.environ.get(CLIENT_AUTH))
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 1
    os.environ.setdefault("PREFECT_FLOWS_HEARTBEAT_FREQUENCY", HEARTBEAT_SECONDS)
    command = [sys.executable, "-m", "prefect", "worker", "start", "--pool", a.pool, "--type", "process"]
    command += ["--limit", str(a.limit), *(["--name", a.name] if a.name else [])]
    os.execv(sys.executable, command)
    return 0  # not reached: exec replaced this process


if __name__ == "__main__":
    sys.exit(main())
