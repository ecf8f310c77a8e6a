"""A PostgreSQL cluster for the stack's Prefect server, kept in the stack's state folder.

The compose stack runs the server on PostgreSQL; ``stack up --database postgres`` runs the same
server settings on this machine's own PostgreSQL binaries (Debian's ``postgresql-NN`` puts
``initdb`` and ``pg_ctl`` under ``/usr/lib/postgresql/NN/bin``), so what the compose stack depends
on is exercised for real without Docker:

- the cluster lives in ``<state>/postgres/data``, created on first use with ``initdb`` (the
  superuser ``prefect``, scram-sha-256 password authentication for every connection);
- its password is generated once and kept in ``<state>/postgres/password`` (mode 0600), never in
  ``stack.json`` or on a command line;
- it listens on 127.0.0.1 only, on a port chosen free at first start and kept, with no Unix
  socket (nothing outside the stack connects to it);
- PostgreSQL refuses to run as root, so where this process is root the cluster's files belong to
  the machine's ``postgres`` user and its commands run as that user (``runuser``). That user may
  not be able to enter the state folder (below ``/root`` or a test's private temporary folder),
  so its files then live in that user's home, ``~postgres/cabi/<digest of the state folder>``,
  and ``<state>/postgres/data`` links there; :func:`remove` deletes both.

The server's connection URL (:func:`connection_url`) is what compose writes for its server:
``postgresql+asyncpg://prefect:<password>@<host>:<port>/prefect`` in
:data:`DATABASE_URL_SETTING` (a test compares the two).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import os
import pwd
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path
from urllib.parse import quote

DATABASE_URL_SETTING = "PREFECT_API_DATABASE_CONNECTION_URL"
USER = "prefect"
DATABASE = "prefect"
OWNER_WHEN_ROOT = "postgres"
INSTALL_HINT = (
    "PostgreSQL's server binaries (initdb, pg_ctl) are not on PATH or under /usr/lib/postgresql/*/bin: "
    "install them (Debian: apt install postgresql-15), or give --database-url URL of a server you run"
)


class DatabaseError(RuntimeError):
    """The stack's database cannot be created or started: one line for the user."""


def binaries() -> Path:
    """The folder holding ``initdb`` and ``pg_ctl``: PATH's first, else the newest Debian
    ``/usr/lib/postgresql/<version>/bin``."""
    on_path = shutil.which("pg_ctl")
    if on_path and (Path(on_path).resolve().parent / "initdb").exists():
        return Path(on_path).resolve().parent
    versions = sorted(
        (p for p in Path("/usr/lib/postgresql").glob("*/bin") if (p / "initdb").exists() and (p / "pg_ctl").exists()),
        key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0,
    )
    if not versions:
        raise DatabaseError(INSTALL_HINT)
    return versions[-1]


def folder(state: Path) -> Path:
    """Where the stack keeps its database files: the password, and the data (or a link to it)."""
    return state / "postgres"


def data_dir(state: Path) -> Path:
    """The cluster's data folder as the stack shows it (``<state>/postgres/data``, a link where
    the files live in the cluster user's home)."""
    return folder(state) / "data"


def _data(state: Path) -> Path:
    """The data folder itself: what PostgreSQL's commands are given (its user may not be able to
    follow the state folder's link)."""
    return cluster_home(state) / "data"


def cluster_home(state: Path) -> Path:
    """The folder of the cluster's own files (data, log): the state folder's, or for root the
    cluster user's home (see the module docstring)."""
    owner = _owner()
    if owner is None:
        return folder(state)
    key = hashlib.sha256(str(state.resolve()).encode()).hexdigest()[:16]
    return Path(owner.pw_dir) / "cabi" / key


def password(state: Path) -> str:
    """The cluster's password, generated on first use into a 0600 file of this user."""
    path = folder(state) / "password"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as out:
            out.write(secrets.token_urlsafe(32))
    return path.read_text().strip()


def connection_url(host: str, port: int, secret: str, driver: str = "postgresql+asyncpg") -> str:
    return f"{driver}://{USER}:{quote(secret, safe='')}@{host}:{port}/{DATABASE}"


def redacted(url: str) -> str:
    """``url`` with its password replaced: what may be printed or recorded."""
    head, at, tail = url.rpartition("@")
    if not at or "://" not in head:
        return url
    scheme, _, credentials = head.partition("://")
    return f"{scheme}://{credentials.split(':', 1)[0]}:***@{tail}"


def _owner() -> pwd.struct_passwd | None:
    """The user the cluster runs as when this process is root (None: this process's user)."""
    if os.geteuid() != 0:
        return None
    try:
        return pwd.getpwnam(OWNER_WHEN_ROOT)
    except KeyError:
        raise DatabaseError(
            f"PostgreSQL refuses to run as root and this machine has no {OWNER_WHEN_ROOT!r} user to run it as: "
            "run the stack as another user, or give --database-url"
        ) from None


def _run(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    owner = _owner()
    command = ["runuser", "-u", owner.pw_name, "--", *args] if owner else args
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, cwd="/")
    if done.returncode != 0:
        last = (done.stderr.strip() or done.stdout.strip()).splitlines()
        raise DatabaseError(f"{Path(args[0]).name} failed: {last[-1] if last else f'exit {done.returncode}'}")
    return done


def _hand_over(path: Path) -> None:
    """Give ``path`` to the cluster's user where this process is root (PostgreSQL refuses root)."""
    owner = _owner()
    if owner:
        os.chown(path, owner.pw_uid, owner.pw_gid)


def ensure_cluster(state: Path) -> bool:
    """Create the cluster if it does not exist; True when it was created now."""
    data = data_dir(state)
    if (_data(state) / "PG_VERSION").exists():
        return False
    secret = password(state)
    home = cluster_home(state)
    home.mkdir(parents=True, exist_ok=True)
    _hand_over(home)
    target = home / "data"
    if target.exists():  # a half-made cluster (initdb killed): made again
        shutil.rmtree(target)
    if home != folder(state):
        data.unlink(missing_ok=True)
        data.symlink_to(target, target_is_directory=True)
    with tempfile.NamedTemporaryFile("w", dir=home, delete=False) as pwfile:
        pwfile.write(secret)
    _hand_over(Path(pwfile.name))
    try:
        _run(
            [
                str(binaries() / "initdb"),
                "-D",
                str(target),
                "-U",
                USER,
                "--auth=scram-sha-256",
                f"--pwfile={pwfile.name}",
                "--encoding=UTF8",
                "--locale=C",
                "--no-instructions",
            ],
            timeout=300,
        )
    finally:
        os.unlink(pwfile.name)
    return True


def remove(state: Path) -> None:
    """Delete the cluster's files (stopped first) and the stack's database folder."""
    with contextlib.suppress(DatabaseError):
        stop(state, "immediate")
    shutil.rmtree(cluster_home(state), ignore_errors=True)
    shutil.rmtree(folder(state), ignore_errors=True)


def start(state: Path, port: int) -> int:
    """Start the cluster on 127.0.0.1:``port`` (waiting until it accepts connections) and create
    the Prefect database on first start; returns the postmaster's pid."""
    created = ensure_cluster(state)
    data = _data(state)
    options = f"-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories=''"
    log = cluster_home(state) / "postgres.log"
    _run([str(binaries() / "pg_ctl"), "-D", str(data), "-l", str(log), "-o", options, "-w", "-t", "90", "start"])
    if created or not _has_database(port, password(state)):
        _create_database(port, password(state))
    return postmaster_pid(state)


def postmaster_pid(state: Path) -> int:
    """The running postmaster's pid, from the first line of its ``postmaster.pid``."""
    return int((_data(state) / "postmaster.pid").read_text().split()[0])


def stop(state: Path, mode: str = "fast") -> None:
    """``pg_ctl stop -m mode``: ``fast`` ends the sessions and shuts down cleanly; ``immediate``
    is a crash (recovery from the WAL at the next start)."""
    if (_data(state) / "postmaster.pid").exists():
        _run([str(binaries() / "pg_ctl"), "-D", str(_data(state)), "-m", mode, "-w", "-t", "60", "stop"])


def _fetch(port: int, secret: str, sql: str) -> list:
    """Rows of ``sql`` on the maintenance database, through the driver the server uses."""
    import asyncpg  # why: only the Postgres path needs the driver

    async def query() -> list:
        connection = await asyncpg.connect(
            host="127.0.0.1", port=port, user=USER, password=secret, database="postgres", timeout=30
        )
        try:
            return await connection.fetch(sql)
        finally:
            await connection.close()

    return asyncio.run(query())


def _has_database(port: int, secret: str) -> bool:
    return bool(_fetch(port, secret, f"SELECT 1 FROM pg_database WHERE datname = '{DATABASE}'"))


def _create_database(port: int, secret: str) -> None:
    _fetch(port, secret, f"CREATE DATABASE {DATABASE}")
