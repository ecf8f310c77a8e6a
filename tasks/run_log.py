"""Dashboard plumbing for tasks and flows: run loggers, progress artifacts, artifact keys.

Everything here degrades to nothing outside a Prefect run (``task.fn(...)`` in tests), so the
stage logic stays callable without a server.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import cast
from uuid import UUID

from prefect import get_run_logger
from prefect.artifacts import create_progress_artifact, update_progress_artifact
from prefect.context import FlowRunContext, TaskRunContext
from prefect.exceptions import MissingContextError
from prefect.logging.handlers import APILogHandler

from cabi_core.progress import Bar, progress_bar


def run_logger() -> logging.Logger | logging.LoggerAdapter:
    """Prefect's run logger inside a run; a plain logger otherwise."""
    try:
        return get_run_logger()
    except MissingContextError:
        return logging.getLogger("cabi")


class _InPrefectRun(logging.Filter):
    """Passes records logged inside a flow or task run, the only ones the API can file."""

    def filter(self, record: logging.LogRecord) -> bool:
        return FlowRunContext.get() is not None or TaskRunContext.get() is not None


def forward_core_logs() -> None:
    """Send what ``cabi_core`` logs (its ``cabi.*`` loggers) inside a run to that run's page.

    The core knows nothing of Prefect, so its warnings (a damaged group recomputed, a checkpoint
    set aside, a lease held by another host) would otherwise reach only the process's stderr,
    which a dashboard user never sees. Records outside a run stay on stderr only. Idempotent, and
    a no-op where ``PREFECT_LOGGING_EXTRA_LOGGERS`` already attached Prefect's handler.
    """
    core = logging.getLogger("cabi")
    if any(isinstance(h, APILogHandler) for h in core.handlers):
        return
    handler = APILogHandler()
    handler.addFilter(_InPrefectRun())
    core.addHandler(handler)


forward_core_logs()  # every task and flow module imports this one, in every worker process


def artifact_key(*parts: object) -> str:
    """Prefect artifact keys allow lowercase letters, digits and dashes only."""
    text = "-".join(str(p) for p in parts).lower()
    return re.sub(r"-+", "-", re.sub(r"[^a-z0-9-]", "-", text)).strip("-")[:100]


class StageProgress:
    """A tqdm bar (on a terminal) plus a Prefect progress artifact, updated at most every
    ``every`` seconds so a fast loop does not flood the API."""

    def __init__(self, bar: Bar, total: int, description: str, every: float = 5.0) -> None:
        self.bar, self.total, self.every = bar, max(total, 1), every
        self.artifact: UUID | None = None
        self._last = 0.0
        try:
            if TaskRunContext.get() is not None:
                self.artifact = cast(UUID, create_progress_artifact(progress=0.0, description=description))
        except Exception:  # the dashboard is a convenience: never fail a stage over it
            self.artifact = None

    def update_to(self, n: int, **postfix: str) -> None:
        self.bar.update_to(n, **postfix)
        now = time.monotonic()
        if self.artifact is not None and (now - self._last >= self.every or n >= self.total):
            self._last = now
            try:
                update_progress_artifact(self.artifact, progress=100.0 * min(n, self.total) / self.total)
            except Exception:
                self.artifact = None


@contextmanager
def stage_progress(total: int, desc: str, unit: str = "it") -> Iterator[StageProgress]:
    with progress_bar(total, desc, unit=unit) as bar:
        progress = StageProgress(bar, total, desc)
        yield progress
        progress.update_to(total)
