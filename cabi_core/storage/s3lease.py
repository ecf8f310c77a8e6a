"""Stage leases on an S3 root: one object per stage group, taken with a conditional write.

Why this mechanism: the lease must hold between machines that share only the bucket and the
Prefect server. The object store already offers an atomic test-and-set: a PUT with
``If-None-Match: *`` succeeds for exactly one writer of a key (412 for the others), and a PUT or
DELETE with ``If-Match: <etag>`` only replaces or removes the version its caller last saw. That
needs no extra service (a Prefect concurrency limit would tie every stage of the library to the
orchestrator, which ``cabi_core`` knows nothing of) and keeps the lease beside the data it guards.

- take: ``PUT <key> If-None-Match: *`` with the holder (host, machine, pid, time);
- heartbeat: every ``heartbeat`` s the holder rewrites the object with ``If-Match`` on its own
  ETag, so the object's ``Last-Modified`` (the server's clock, never a worker's) says it lives;
- expiry: a waiter that sees the object unchanged for more than ``stale_after`` s (server time:
  the response's ``Date`` against ``Last-Modified``), or held by a dead process of its own
  machine, takes it over with ``PUT If-Match: <the ETag it judged>``: of several breakers only
  one wins, and a holder that beat in between keeps its lease;
- release: ``DELETE If-Match: <own ETag>``, so a holder that was taken over never deletes the
  new holder's lease.

A holder whose heartbeat finds its lease taken over, or that could not refresh it for nearly
``stale_after``, marks it lost (:class:`~cabi_core.storage.leasehold.Held`); its stage checks
that right before committing and fails instead, so the new holder's commit stands.

Each lease body carries a random id: a conditional PUT whose reply was lost is retried by
botocore and then answered 412 (our own write changed the ETag); reading the object back and
finding our id tells that apart from a takeover. One request is bounded (short timeouts, two
tries), so one beat never lasts anywhere near ``stale_after``.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from email.utils import parsedate_to_datetime
from typing import Any, NamedTuple

from cabi_core.processes import machine_id, pid_alive
from cabi_core.storage import objectstore
from cabi_core.storage.leasehold import Held

log = logging.getLogger("cabi.lease")

PRECONDITION = {"PreconditionFailed", "412", "ConditionalRequestConflict", "409"}
MISSING = {"NoSuchKey", "404", "NotFound"}


# one lease request: at most 2 tries (botocore's max_attempts counts retries) of 3 s to connect
# and 5 s to read, far below stale_after: a beat that hangs must not outlast the lease
LEASE_REQUESTS = {"connect_timeout": 3.0, "read_timeout": 5.0, "max_attempts": 1}
MAX_REQUEST_S = (LEASE_REQUESTS["max_attempts"] + 1) * (
    LEASE_REQUESTS["connect_timeout"] + LEASE_REQUESTS["read_timeout"]
)


class ObjectLeaseTimeout(TimeoutError):
    pass


class ObjectLeaseError(objectstore.RootError):
    """A lease request the store refused for a reason other than the lease itself (no bucket,
    access denied, unreachable): one line naming the lease."""


def lease_url(store: str, group: str) -> str:
    """``s3://…/<dataset>/locks/<store name>/<group with '/' as '-'>.lease``: outside the Zarr store."""
    path = objectstore.StorePath(store)
    return str(path.parent / "locks" / path.stem / f"{group.replace('/', '-')}.lease")


def _holder(lease_id: str) -> dict[str, Any]:
    return {
        "id": lease_id,
        "host": socket.gethostname(),
        "machine": machine_id(),
        "pid": os.getpid(),
        "thread": threading.get_ident(),
        "since": time.time(),
    }


class Seen(NamedTuple):
    """One look at a held lease: its ETag, age by the server's clock, and holder."""

    etag: str
    age: float
    holder: dict[str, Any] | None


def _code(err: Exception) -> str:
    response = getattr(err, "response", None) or {}
    return str(response.get("Error", {}).get("Code", "")) or str(
        response.get("ResponseMetadata", {}).get("HTTPStatusCode", "")
    )


def _is(err: Exception, codes: set[str]) -> bool:
    return _code(err) in codes


class ObjectLease:
    """The conditional requests on one lease object (``s3://bucket/key``)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.bucket, self.key = objectstore.split_url(url)
        settings = objectstore.ObjectStoreSettings.from_env().model_copy(update=LEASE_REQUESTS)
        self.client = objectstore.s3_client(settings)
        self.etag: str | None = None
        self.id = uuid.uuid4().hex  # in the body: tells our own writes from another holder's

    def _error(self, err: Exception) -> ObjectLeaseError:
        return ObjectLeaseError(f"lease {self.url}: {objectstore.explain(err, self.bucket)}")

    def try_take(self) -> bool:
        return self._put(IfNoneMatch="*")

    def take_over(self, seen: Seen) -> bool:
        return self._put(IfMatch=seen.etag)

    def _put(self, **condition: str) -> bool:
        body = json.dumps(_holder(self.id)).encode()
        try:
            out = self.client.put_object(Bucket=self.bucket, Key=self.key, Body=body, **condition)
        except Exception as err:
            # a 412 may answer botocore's retry of our own PUT that landed (its reply lost), and
            # an error may hide a PUT that landed too: the object's id says whose it is
            if self._adopt():
                return True
            if _is(err, PRECONDITION | MISSING):  # another holder, or it vanished before our If-Match
                return False
            raise self._error(err) from None
        self.etag = out["ETag"]
        return True

    def _adopt(self) -> bool:
        """Take the server's ETag as ours if the object there holds our id."""
        try:
            seen = self.look()
        except ObjectLeaseError:
            return False
        if seen is None or not isinstance(seen.holder, dict) or seen.holder.get("id") != self.id:
            return False
        self.etag = seen.etag
        return True

    def look(self) -> Seen | None:
        """The lease as the server has it now, or None when nobody holds it."""
        try:
            out = self.client.get_object(Bucket=self.bucket, Key=self.key)
            body = out["Body"].read()
        except Exception as err:
            if _is(err, MISSING):
                return None
            raise self._error(err) from None
        served = out["ResponseMetadata"].get("HTTPHeaders", {}).get("date")
        now = parsedate_to_datetime(served).timestamp() if served else time.time()
        try:
            holder = json.loads(body)
        except ValueError:
            holder = None
        return Seen(out["ETag"], now - out["LastModified"].timestamp(), holder if isinstance(holder, dict) else None)

    def taken_by_another(self) -> str | None:
        """Why the lease is no longer ours as the server has it now; None while it is ours, or
        when the server cannot be asked (the heartbeats' silence decides then)."""
        try:
            seen = self.look()
        except ObjectLeaseError as err:
            log.warning("%s", err)
            return None
        if seen is None:
            return "the lease object was deleted"
        if (seen.holder or {}).get("id") != self.id:
            return f"another holder took it over ({seen.holder})"
        return None

    def beat(self) -> bool:
        """Rewrite our lease (Last-Modified moves on); False when it is no longer ours."""
        assert self.etag is not None
        return self._put(IfMatch=self.etag)

    def release(self) -> None:
        """Delete the lease if it is still ours (If-Match on our ETag)."""
        if self.etag is None:
            return
        try:
            self._delete_if_ours()
        except Exception as err:
            if _code(err) in {"NotImplemented", "501"}:  # a server without conditional deletes
                self._release_unconditionally()
            else:
                log.warning("%s not released (%s); it expires after its last heartbeat", self.url, err)

    def _delete_if_ours(self) -> None:
        try:
            self.client.delete_object(Bucket=self.bucket, Key=self.key, IfMatch=self.etag)
            return
        except Exception as err:
            if not _is(err, PRECONDITION | MISSING):
                raise
        # our ETag is stale: a beat of ours may have landed unseen, or another holder took over
        if self._adopt():
            self.client.delete_object(Bucket=self.bucket, Key=self.key, IfMatch=self.etag)
        else:
            log.warning("%s was taken over by another holder before we released it", self.url)

    def _release_unconditionally(self) -> None:
        """Without conditional deletes: delete only what we see is ours (a small race remains);
        a failure is logged, never raised over the block's own outcome."""
        try:
            seen = self.look()
            if seen is not None and (seen.etag == self.etag or (seen.holder or {}).get("id") == self.id):
                self.client.delete_object(Bucket=self.bucket, Key=self.key)
        except Exception as err:
            log.warning("%s not released (%s); it expires after its last heartbeat", self.url, err)


def is_stale(seen: Seen, stale_after: float) -> bool:
    """Not refreshed for ``stale_after`` s, or held by a dead process of this very machine."""
    if seen.age > stale_after:
        return True
    holder = seen.holder
    if holder is None:  # unreadable body: judge by age only
        return False
    pid = holder.get("pid")
    if holder.get("machine") != machine_id() or not isinstance(pid, int):  # malformed: by age only
        return False
    return not pid_alive(pid)


def waiting_message(url: str, seen: Seen, stale_after: float) -> str:
    holder = seen.holder or {}
    who = f"pid {holder.get('pid')} on {holder.get('host')}" if holder else "an unknown holder"
    where = "this machine" if holder.get("machine") == machine_id() else "another machine"
    return (
        f"waiting for {url}: held by {who} ({where}); the wait ends when it finishes, or at most "
        f"{stale_after:.0f} s after its last heartbeat if it is gone"
    )


def _acquire(lease: ObjectLease, stale_after: float, timeout: float | None, poll: float) -> None:
    deadline = None if timeout is None else time.monotonic() + timeout
    announced = False
    while not lease.try_take():
        seen = lease.look()
        if seen is None:
            continue  # released between our PUT and our look
        if is_stale(seen, stale_after):
            log.warning("taking over the stale lease %s (holder %s, %.0f s old)", lease.url, seen.holder, seen.age)
            if lease.take_over(seen):
                return
            continue
        if not announced:
            log.warning("%s", waiting_message(lease.url, seen, stale_after))
            announced = True
        if deadline is not None and time.monotonic() > deadline:
            raise ObjectLeaseTimeout(f"lease {lease.url} still held by {seen.holder} after {timeout:.0f} s")
        time.sleep(poll)


def _beat(lease: ObjectLease, held: Held) -> bool:
    """One refresh; False once the lease is lost (taken over, or silent for too long)."""
    try:
        if not lease.beat():
            held.lose("another holder took it over (our heartbeats were late)")
            return False
        held.ok()
    except Exception as err:  # the store busy or unreachable a moment: the next beat tries again
        log.warning("heartbeat of %s failed: %s", lease.url, err)
    return held.check_silence()


@contextmanager
def object_lease(
    url: str, *, stale_after: float = 90.0, heartbeat: float = 15.0, timeout: float | None = None, poll: float = 1.0
) -> Iterator[Held]:
    """Hold the lease object at ``url`` for the duration of the block (waiting for it if needed);
    the handle's :meth:`~Held.ensure_held` says, before a commit, whether it is still ours."""
    lease = ObjectLease(url)
    _acquire(lease, stale_after, timeout, poll)
    held = Held(url, stale_after=stale_after, heartbeat=heartbeat)
    held.confirm = lease.taken_by_another
    held.start_heartbeat(lambda: _beat(lease, held))
    try:
        yield held
    finally:
        # a beat in flight (bounded by the lease client's timeouts) lands before the release
        held.stop_heartbeat(timeout=MAX_REQUEST_S + 5)
        lease.release()
