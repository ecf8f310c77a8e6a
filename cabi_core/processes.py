"""The processes of this machine: whether one lives, which one a pid names, who listens on a port.

A pid is reused once its process is gone, and means nothing on another machine, so every
question here is asked with what pins one process down: its command line and start time (within
one kernel boot), or the machine id (boot id and pid namespace) a lease records beside the pid.
The leases ask whether a holder lives; the local stack asks which of its processes still run and
who holds the port it wants; a command line asks whether a stack it could use is up.
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path
from typing import Any


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (a zombie, exited but not yet reaped, is gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def boot_id() -> str:
    """The kernel's boot id: a process's start time means something only within one boot."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def machine_id() -> str:
    """What tells two machines apart even under one hostname: the kernel's boot id and this
    process's pid namespace (containers on one kernel have their own). A pid is judged alive or
    dead only by a process with the same machine id."""
    boot = boot_id() or "?"
    try:
        namespace = os.readlink("/proc/self/ns/pid")
    except OSError:
        namespace = "?"
    return f"{socket.gethostname()}|{boot}|{namespace}"


def process_identity(pid: int) -> dict[str, Any] | None:
    """A live process's pid, command line and start time (clock ticks after boot, with the boot
    id): together they name one process, whereas a pid is reused once its process is gone."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        for _ in range(100):  # a process still inside exec (just spawned) shows an empty one for a moment
            if cmdline:
                break
            time.sleep(0.01)
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    if fields[0] == "Z":
        return None
    return {
        "pid": pid,
        "cmdline": [part.decode(errors="replace") for part in cmdline.split(b"\0") if part],
        "start_ticks": int(fields[19]),
        "boot_id": boot_id(),
    }  # stat field 22 is starttime


def _listening_inodes(port: int) -> set[str]:
    """Socket inodes listening on TCP ``port`` (any address, IPv4 or IPv6)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == "0A":  # 0A: LISTEN
                inodes.add(fields[9])
    return inodes


def listening_pids(port: int) -> set[int]:
    """The processes (of this user; others' are unreadable) with a socket listening on ``port``."""
    wanted = {f"socket:[{inode}]" for inode in _listening_inodes(port)}
    found: set[int] = set()
    if not wanted:
        return found
    for fd_dir in Path("/proc").glob("[0-9]*/fd"):
        try:
            if any(os.readlink(fd) in wanted for fd in fd_dir.iterdir()):
                found.add(int(fd_dir.parent.name))
        except OSError:  # gone, or another user's
            continue
    return found


def describe(pid: int) -> str:
    identity = process_identity(pid)
    cmd = " ".join(identity["cmdline"]) if identity else "?"
    return f"pid {pid} ({cmd[:160]})"


def port_holder(port: int, host: str = "127.0.0.1") -> str | None:
    """None when a server could bind ``host``:``port``; else who holds it, as far as /proc says."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds: TIME_WAIT is no holder
        try:
            probe.bind((host, port))
            return None
        except OSError:
            pass
    pids = listening_pids(port)
    if pids:
        return ", ".join(describe(pid) for pid in sorted(pids))
    return "a process this user cannot see (another user's, or another network namespace)"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
