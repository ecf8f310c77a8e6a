"""Per-stage leases: two runs that need the same group never compute it at the same time.

A lease is a small file created with O_EXCL (atomic on POSIX filesystems, NFS v3+ included)
holding who took it (host, pid, time, a random id). The holder refreshes its mtime from a
background thread while the file still holds its id;
a lease whose holder is a dead process on this host, or whose mtime is older than ``stale_after``
seconds (a crashed machine), is broken by the next taker. A waiter polls until the lease is free,
then takes it itself and re-checks the store: whoever waited usually finds the group committed
and reuses it. A holder whose file was broken, or whose heartbeat stopped or went silent, is
told by :meth:`~cabi_core.storage.leasehold.Held.ensure_held` before it commits.

On an ``s3://`` root the lease is an object beside the store, taken by the object store's own
conditional write (:mod:`cabi_core.storage.s3lease`), so it holds across machines that share
nothing but the bucket. For other fsspec URLs :func:`stage_lease` is a no-op and says so once in
the log.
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
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from cabi_core.processes import pid_alive
from cabi_core.storage import objectstore, s3lease
from cabi_core.storage.leasehold import Held, LeaseLost

__all__ = ["Held", "LeaseLost", "LeaseTimeout", "lease", "lease_path", "stage_lease"]

log = logging.getLogger("cabi.lease")
_warned_remote = False


class LeaseTimeout(TimeoutError):
    pass


def lease_path(store: str, group: str) -> Path:
    """``<store's folder>/locks/<store name>/<group with '/' as '-'>.lease``: outside the Zarr store."""
    store_path = Path(store)
    return store_path.parent / "locks" / store_path.stem / f"{group.replace('/', '-')}.lease"


def _holder(lease_id: str) -> dict:
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "thread": threading.get_ident(),
        "since": time.time(),
        "id": lease_id,
    }


def _read(path: Path) -> dict | None:
    """The holder in a lease file; None when unreadable, ``{}`` when it holds something else."""
    try:
        holder = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return holder if isinstance(holder, dict) else {}


def is_stale(path: Path, stale_after: float) -> bool:
    try:
        age = time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return False
    if age > stale_after:
        return True
    holder = _read(path)
    if holder is None:  # being written right now, or torn by a crash: judge by age only
        return age > 5.0
    pid = holder.get("pid")
    if not isinstance(pid, int):  # a body of something else: only its age (above) can break it
        return False
    return holder.get("host") == socket.gethostname() and not pid_alive(pid)


def waiting_message(path: Path, holder: dict | None, stale_after: float) -> str:
    """Who holds the lease and how long the wait can last, for a user watching a silent run."""
    who = "an unknown holder" if not holder else f"pid {holder.get('pid')} on {holder.get('host')}"
    where = "this host" if holder and holder.get("host") == socket.gethostname() else "another host"
    return (
        f"waiting for {path.name}: held by {who} ({where}); the wait ends when it finishes, or at most "
        f"{stale_after:.0f} s after its last heartbeat if it is gone"
    )


def _try_take(path: Path, lease_id: str) -> bool:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        json.dump(_holder(lease_id), f)
    return True


def _ours(path: Path, lease_id: str) -> bool:
    holder = _read(path)
    return holder is not None and holder.get("id") == lease_id


@contextmanager
def lease(
    path: Path, *, stale_after: float = 90.0, heartbeat: float = 15.0, timeout: float | None = None, poll: float = 0.5
) -> Iterator[Held]:
    """Hold the lease at ``path`` for the duration of the block (waiting for it if needed); the
    handle's :meth:`~Held.ensure_held` says, before a commit, whether it is still ours."""
    lease_id = uuid.uuid4().hex
    deadline = None if timeout is None else time.monotonic() + timeout
    announced = False
    while not _try_take(path, lease_id):
        judged = _read(path)
        if is_stale(path, stale_after):
            log.warning("breaking the stale lease %s (holder %s)", path, judged)
            _break(path, judged)
            continue
        if not announced:
            log.warning("%s", waiting_message(path, judged, stale_after))
            announced = True
        if deadline is not None and time.monotonic() > deadline:
            raise LeaseTimeout(f"lease {path} still held by {_read(path)} after {timeout:.0f} s")
        time.sleep(poll)
    held = Held(path, stale_after=stale_after, heartbeat=heartbeat)
    held.confirm = lambda: None if _ours(path, lease_id) else "the lease file was removed or rewritten by another taker"
    held.start_heartbeat(lambda: _beat(path, lease_id, held))
    try:
        yield held
    finally:
        held.stop_heartbeat()  # a utime takes no time; after it no beat touches the file
        if _ours(path, lease_id):  # never remove a lease a breaker has given to another holder
            with suppress(FileNotFoundError):
                path.unlink()


def _break(path: Path, judged: dict | None) -> None:
    """Remove a stale lease: rename it aside first and put it back if, in between, another
    breaker already replaced it with a live lease (the one we judged is then gone)."""
    tomb = path.with_name(f"{path.name}.broken-{os.getpid()}-{threading.get_ident()}")
    try:
        os.replace(path, tomb)
    except FileNotFoundError:
        return
    if _read(tomb) != judged and not path.exists():
        os.replace(tomb, path)
    else:
        tomb.unlink(missing_ok=True)


def _beat(path: Path, lease_id: str, held: Held) -> bool:
    """Refresh the lease if the file is still ours; False once it is lost."""
    if not _ours(path, lease_id):
        if not path.exists() or _read(path) is not None:  # gone, or another holder's: a breaker judged us stale
            held.lose("the lease file was removed or rewritten by another taker")
            return False
    else:
        try:
            os.utime(path)
            held.ok()
        except FileNotFoundError:
            held.lose("the lease file was removed by another taker")
            return False
        except OSError as err:  # the filesystem busy a moment: the next beat tries again
            log.warning("heartbeat of %s failed: %s", path, err)
    return held.check_silence()


@contextmanager
def stage_lease(store: str, group: str, **kwargs: Any) -> Iterator[Held]:
    """The lease of one stage's group: a file for a local root, an object for an ``s3://`` root
    (same layout, ``<store's folder>/locks/…``); a no-op for other fsspec URLs. The handle's
    ``ensure_held()`` (a no-op without a lease) raises :class:`LeaseLost` once it is not ours."""
    global _warned_remote
    kind = objectstore.scheme(store)
    if kind == "s3":
        with s3lease.object_lease(s3lease.lease_url(store, group), **kwargs) as held:
            held.group = group
            yield held
        return
    if kind != "file":
        if not _warned_remote:
            log.warning("stage leases need a local, mounted or s3:// root; %s is not: none taken", store)
            _warned_remote = True
        yield Held.none()
        return
    with lease(lease_path(store.removeprefix("file://"), group), **kwargs) as held:
        held.group = group
        yield held
