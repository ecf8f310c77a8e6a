"""Which orchestration failures deserve another try, and the one retry loop that gives it.

A cell's work is idempotent (a committed stage is reused, training resumes from its checkpoint),
so calling a stage or a cell again is always safe; what must not happen is retrying a real error
(a missing dataset, a bad config) as if it were weather. *Transient* here means the orchestration
layer failed, not the work: the Prefect API answered 5xx or 429 (SQLite's "database is locked"
comes back as 503 under load), the connection dropped, or a run Crashed because its process or
worker was killed. Prefect's client already retries each request a few times; these retries sit
one level up, around a whole stage or cell, and wait longer.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

import httpx

T = TypeVar("T")

TRANSIENT_STATUS = frozenset({408, 429, 500, 502, 503, 504})
# what such failures look like once they are only a state's message (a dispatched cell's run)
_TRANSIENT_TEXT = (
    "503 Service Unavailable",
    "502 Bad Gateway",
    "504 Gateway Timeout",
    "429 Too Many Requests",
    "database is locked",
    "ConnectError",
    "ConnectTimeout",
    "ReadTimeout",
    "RemoteProtocolError",
)


def is_transient_error(err: BaseException) -> bool:
    """True for an API answer in :data:`TRANSIENT_STATUS` or a dropped connection."""
    if isinstance(err, httpx.HTTPStatusError):
        return err.response.status_code in TRANSIENT_STATUS
    return isinstance(err, httpx.TransportError)


def is_transient_state(state: Any) -> bool:
    """True for a Crashed run (its process or worker died) or a run Failed by the API."""
    if state is None:
        return False
    if state.is_crashed():
        return True
    return bool(state.is_failed()) and any(text in (state.message or "") for text in _TRANSIENT_TEXT)


_sleep = time.sleep  # tests replace it


def with_retries(
    call: Callable[[], T],
    *,
    what: str,
    attempts: int = 5,
    first_wait: float = 5.0,
    log: logging.Logger | logging.LoggerAdapter | None = None,
    on_retry: Callable[[], None] | None = None,
) -> T:
    """``call()``, again after a transient error, waiting ``first_wait`` × 2ⁱ (5 tries: 2.5 min);
    ``on_retry`` is told of each new try (the grid counts them)."""
    for attempt in range(attempts):
        try:
            return call()
        except Exception as err:
            if attempt == attempts - 1 or not is_transient_error(err):
                raise
            wait = first_wait * 2**attempt
            if log is not None:
                log.warning(
                    "%s: %s: %s; trying again in %.0f s (%d of %d)",
                    what,
                    type(err).__name__,
                    str(err).split(" - ")[0],
                    wait,
                    attempt + 2,
                    attempts,
                )
            if on_retry is not None:
                on_retry()
            _sleep(wait)
    raise AssertionError("unreachable")
