"""What a lease's holder keeps while it holds it: whether the lease is still its own.

A holder computes for minutes or hours under its lease; a heartbeat thread refreshes it. If the
heartbeat finds the lease taken over, or has not refreshed it for so long that a waiter may
already judge it stale, the holder must not commit: another holder may have wiped the group and
be writing it, and a commit then would seal a group with arrays missing (the checksums cover
only the arrays present at commit). :meth:`Held.ensure_held`, called right before a commit, turns
that into a :class:`LeaseLost` error, so the attempt fails and the other holder's commit stands.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger("cabi.lease")


class LeaseLost(RuntimeError):
    """The lease of a stage group is no longer ours: the group must not be committed."""


class Held:
    """A held lease (or none, where the root offers none): ``lost`` and the monotonic time of
    the last successful heartbeat, kept by the heartbeat thread and read by the holder."""

    def __init__(self, where: object, *, stale_after: float = 90.0, heartbeat: float = 15.0) -> None:
        self.where = where
        self.group: str | None = None
        self.lost = threading.Event()
        self.why = ""
        self.last_ok = time.monotonic()
        # a waiter breaks the lease after stale_after without a refresh: give up well before it,
        # leaving two heartbeats of margin (a beat in flight, clocks that differ a little)
        self.silence = max(stale_after - 2 * heartbeat, heartbeat)
        self.every = heartbeat
        self.thread: threading.Thread | None = None
        self._stop = threading.Event()
        # asks the store itself whose the lease is now (None: ours): a breaker may have struck
        # since the last beat, and a commit takes a moment, not a heartbeat's interval
        self.confirm: Callable[[], str | None] | None = None

    @classmethod
    def none(cls) -> Held:
        """No lease taken (a root without one): :meth:`ensure_held` never raises."""
        return cls(None)

    def start_heartbeat(self, beat: Callable[[], bool]) -> None:
        """Call ``beat`` (one refresh; False once the lease is lost) every ``heartbeat`` s from a
        daemon thread until :meth:`stop_heartbeat`."""
        self.thread = threading.Thread(target=self._beat_until_stopped, args=(beat,), daemon=True)
        self.thread.start()

    def stop_heartbeat(self, timeout: float | None = None) -> None:
        """Stop beating and wait (at most ``timeout`` s) for a beat in flight to land."""
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout)

    def _beat_until_stopped(self, beat: Callable[[], bool]) -> None:
        try:
            while not self._stop.wait(self.every) and beat():
                pass
        except BaseException as err:  # a heartbeat that dies must not leave its holder believing
            self.lose(f"its heartbeat failed ({type(err).__name__}: {err})")
            raise

    def ok(self) -> None:
        self.last_ok = time.monotonic()

    def lose(self, why: str) -> None:
        if not self.lost.is_set():
            self.why = why
            self.lost.set()
            log.error("lease %s lost: %s", self.where, why)

    def check_silence(self) -> bool:
        """Lose the lease when no heartbeat succeeded for ``silence`` s; True while held."""
        quiet = time.monotonic() - self.last_ok
        if quiet > self.silence:
            self.lose(f"no heartbeat succeeded for {quiet:.0f} s (another holder may have taken it over)")
        return not self.lost.is_set()

    def ensure_held(self) -> None:
        """Raise :class:`LeaseLost` unless the lease is still ours; call it right before a commit."""
        if self.where is None:
            return
        if self.thread is not None and not self.thread.is_alive() and not self.lost.is_set():
            self.lose("its heartbeat thread stopped")
        if self.check_silence() and self.confirm is not None:
            why = self.confirm()
            if why:
                self.lose(why)
        if self.lost.is_set():
            name = self.group or str(self.where)
            raise LeaseLost(
                f"stage group {name}: lease {self.where} lost ({self.why}); not committing, "
                "another holder may be computing it (a rerun reuses its commit)"
            )
