"""Finding a dataset's file on disk, and fetching it from D4RL's official URL.

Search order (first hit wins), see :func:`locate`:

1. an explicit ``file``;
2. ``dataset_dir`` (``--dataset-dir``);
3. ``$CABI_DATASET_DIR``;
4. ``$D4RL_DATASET_DIR``, then ``~/.d4rl/datasets`` (D4RL's own cache, D4RL's file names);
5. local Minari datasets (``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``, ``D4RL`` namespace;
   Adroit only — Minari's ``mujoco/*`` sets are different data);
6. a rebuilt copy (``$CABI_REBUILT_DIR`` or ``~/.cabi/rebuilt``);
7. a download from D4RL's URL into the first writable cache dir (when ``download`` is true).

In a directory a file may be named as D4RL names it (``hopper_medium.hdf5``), by its D4RL id
(``hopper-medium-v0.hdf5``) or by the paper's name (``hopper-medium.hdf5``).

Downloads show a tqdm progress bar, resume a partial ``.part`` file with an HTTP Range request
(also after a connection cut mid-way), rename atomically when complete, and record the size and
sha256 in a ``<file>.json`` sidecar.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import re
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tqdm.auto import tqdm

from cabi_core.datasets.errors import DatasetNotFoundError, DownloadError
from cabi_core.datasets.registry import DatasetSpec

ENV_CABI_DIR = "CABI_DATASET_DIR"
ENV_D4RL_DIR = "D4RL_DATASET_DIR"
ENV_MINARI_DIR = "MINARI_DATASETS_PATH"
ENV_REBUILT_DIR = "CABI_REBUILT_DIR"
ENV_DOWNLOAD = "CABI_DOWNLOAD"  # "0" disables downloads by default

# Known checksums of D4RL's files (sha256), where checked on these machines.
KNOWN_SHA256 = {
    "door-v0_demos_clipped.hdf5": "9df6345e28fcec8f44c0af4d6dacc6ef996958b39b568f53df85cf41dd03412b",
}


@dataclass
class Located:
    """Where a dataset was found: ``kind`` is 'hdf5' (D4RL layout) or 'minari'."""

    path: Path
    kind: str
    how: str  # which rule found it, e.g. 'dataset_dir', '$D4RL_DATASET_DIR', 'download'
    tried: list[str] = field(default_factory=list)


def candidate_file_names(spec: DatasetSpec) -> list[str]:
    names = []
    if spec.file_name:
        names.append(spec.file_name)
    if spec.d4rl_id:
        names.append(f"{spec.d4rl_id}.hdf5")
    names.append(f"{spec.name}.hdf5")
    return list(dict.fromkeys(names))


def d4rl_cache_dirs() -> list[tuple[str, Path]]:
    dirs = []
    if os.environ.get(ENV_D4RL_DIR):
        dirs.append((f"${ENV_D4RL_DIR}", Path(os.environ[ENV_D4RL_DIR]).expanduser()))
    dirs.append(("~/.d4rl/datasets", Path("~/.d4rl/datasets").expanduser()))
    return dirs


def rebuilt_dir() -> Path:
    return Path(os.environ.get(ENV_REBUILT_DIR) or "~/.cabi/rebuilt").expanduser()


def minari_root() -> Path:
    return Path(os.environ.get(ENV_MINARI_DIR) or "~/.minari/datasets").expanduser()


def _version_key(p: Path) -> int:
    m = re.search(r"-v(\d+)$", p.name)
    return int(m.group(1)) if m else -1


def find_minari(spec: DatasetSpec, root: Path | None = None) -> Path | None:
    """``<root>/D4RL/<task>/<kind>-v<N>/data/main_data.hdf5`` with the highest N, if present."""
    if spec.domain != "adroit":
        return None
    root = Path(root) if root is not None else minari_root()
    base = root / "D4RL" / spec.task
    if not base.is_dir():
        return None
    versions = sorted(base.glob(f"{spec.kind}-v*"), key=_version_key, reverse=True)
    for vdir in versions:
        f = vdir / "data" / "main_data.hdf5"
        if f.is_file():
            return f
    return None


def _search_dir(spec: DatasetSpec, label: str, d: Path, tried: list[str]) -> Located | None:
    for fname in candidate_file_names(spec):
        p = d / fname
        tried.append(f"{label}: {p}")
        if p.is_file():
            return Located(p, "hdf5", label, tried)
    return None


def download_allowed(download: bool | None) -> bool:
    if download is not None:
        return bool(download)
    return os.environ.get(ENV_DOWNLOAD, "1").strip().lower() not in ("0", "false", "no", "off")


def download_dir() -> Path:
    """Where downloads go: $CABI_DATASET_DIR, else $D4RL_DATASET_DIR, else ~/.d4rl/datasets."""
    for var in (ENV_CABI_DIR, ENV_D4RL_DIR):
        if os.environ.get(var):
            return Path(os.environ[var]).expanduser()
    return Path("~/.d4rl/datasets").expanduser()


def locate(
    spec: DatasetSpec,
    *,
    file: str | os.PathLike | None = None,
    dataset_dir: str | os.PathLike | None = None,
    download: bool | None = None,
    progress: bool = True,
) -> Located:
    """Find (or fetch) the file of ``spec``; :class:`DatasetNotFoundError` lists what was tried."""
    tried: list[str] = []
    if file is not None:
        p = Path(file).expanduser()
        tried.append(f"file: {p}")
        if p.is_file():
            kind = "minari" if p.name == "main_data.hdf5" else "hdf5"
            return Located(p, kind, "file", tried)
        problem = "is a folder, not a file (pass the folder as --dataset-dir)" if p.is_dir() else "does not exist"
        raise DatasetNotFoundError(f"{spec.name}: {p} {problem}. Check the dataset file's path.", tried)
    if dataset_dir is not None:
        d = Path(dataset_dir).expanduser()
        if not d.is_dir():
            tried.append(f"dataset_dir: {d} (not a directory)")
        hit = _search_dir(spec, "dataset_dir", d, tried)
        if hit:
            return hit
        m = find_minari(spec, d)  # a Minari root given as --dataset-dir
        if m:
            return Located(m, "minari", "dataset_dir (minari layout)", tried)
    if os.environ.get(ENV_CABI_DIR):
        hit = _search_dir(spec, f"${ENV_CABI_DIR}", Path(os.environ[ENV_CABI_DIR]).expanduser(), tried)
        if hit:
            return hit
    for label, d in d4rl_cache_dirs():
        hit = _search_dir(spec, label, d, tried)
        if hit:
            return hit
    if spec.domain == "adroit":
        root = minari_root()
        tried.append(f"minari: {root}/D4RL/{spec.task}/{spec.kind}-v*/data/main_data.hdf5")
        m = find_minari(spec, root)
        if m:
            return Located(m, "minari", "minari", tried)
    hit = _search_dir(spec, "rebuilt", rebuilt_dir(), tried)
    if hit:
        return hit
    if spec.url and download_allowed(download):
        dest = download_dir() / (spec.file_name or f"{spec.name}.hdf5")
        tried.append(f"download: {spec.url} -> {dest}")
        try:
            download_file(spec.url, dest, expected_sha256=KNOWN_SHA256.get(dest.name), progress=progress)
            return Located(dest, "hdf5", "download", tried)
        except DownloadError as exc:
            tried[-1] += f" (failed: {exc})"
    elif spec.url:
        tried.append(f"download: disabled ({spec.url})")
    raise DatasetNotFoundError(_not_found_message(spec, tried), tried)


def _not_found_message(spec: DatasetSpec, tried: list[str]) -> str:
    lines = [f"dataset {spec.name} ({spec.d4rl_id or 'not a D4RL set'}) not found. Tried:"]
    lines += [f"  - {t}" for t in tried]
    lines.append("What you can do:")
    if spec.url:
        lines.append(
            f"  - download {spec.url} and pass --dataset-dir DIR (or --file PATH), or put it in "
            f"${ENV_CABI_DIR}, ${ENV_D4RL_DIR} or ~/.d4rl/datasets as {spec.file_name}"
        )
    if spec.minari_id:
        lines.append(f"  - or `minari download {spec.minari_id}` (Minari's copy; not byte-identical to v0)")
    if spec.rebuild:
        lines.append(f"  - or rebuild it offline: {spec.rebuild} --out {rebuilt_dir()}")
    elif spec.kind == "human":
        lines.append("  - human demos cannot be rebuilt: the teleoperated demo file is needed")
    return "\n".join(lines)


# ---- download --------------------------------------------------------------------------------


def file_identity(path: str | os.PathLike) -> tuple[str, int, int, int, int]:
    """What says a file is still the one read before: its resolved path, device, inode, size and
    modification time. A file rewritten or replaced in place changes one of them."""
    p = Path(path).resolve()
    st = p.stat()
    return str(p), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


_DIGESTS: dict[tuple[str, int, int, int, int], str] = {}


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """The file's sha256, computed once per process for an unchanged file: a command checks its
    dataset before its flow starts and the flow keys the dataset stage by the same digest, and a
    D4RL file of 10^6 rows takes seconds to hash."""
    identity = file_identity(path)
    if identity not in _DIGESTS:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(chunk), b""):
                h.update(block)
        _DIGESTS[identity] = h.hexdigest()
    return _DIGESTS[identity]


def _total_from_headers(resp, offset: int) -> int | None:
    cr = resp.headers.get("Content-Range")
    if cr:
        m = re.match(r"bytes\s+(\d+)-(\d+)/(\d+|\*)", cr)
        if m and m.group(3) != "*":
            return int(m.group(3))
    cl = resp.headers.get("Content-Length")
    if cl is not None:
        return int(cl) + (offset if resp.status == 206 else 0)
    return None


def download_file(
    url: str,
    dest: str | os.PathLike,
    *,
    expected_sha256: str | None = None,
    expected_size: int | None = None,
    retries: int = 5,
    timeout: float = 30.0,
    chunk_size: int = 1 << 16,
    progress: bool = True,
    backoff: float = 0.5,
    opener: Callable | None = None,
) -> Path:
    """Fetch ``url`` into ``dest`` with resume, atomic rename and a size/sha256 sidecar.

    Bytes go to ``dest + '.part'``; an interrupted transfer (exception or short read) is retried
    up to ``retries`` times, each time resuming with ``Range: bytes=<have>-`` (a server that
    answers 200 instead of 206 restarts the file). When all bytes are in, the sha256 is checked
    against ``expected_sha256`` (if given), the part file is renamed to ``dest`` in one step and
    ``dest + '.json'`` records url, size and sha256.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    open_url = opener or urllib.request.urlopen
    attempt = 0
    total: int | None = expected_size
    last_error: Exception | None = None
    bar = None
    try:
        while True:
            have = part.stat().st_size if part.exists() else 0
            if total is not None and have == total:
                break
            if total is not None and have > total:
                part.unlink()
                have = 0
            req = urllib.request.Request(url, headers={"User-Agent": "cabi-datasets/1"})
            if have:
                req.add_header("Range", f"bytes={have}-")
            try:
                with open_url(req, timeout=timeout) as resp:
                    status = getattr(resp, "status", 200)
                    if have and status != 206:
                        have = 0  # server ignored Range: start over
                    total = _total_from_headers(resp, have) or total
                    if bar is None and progress:
                        bar = tqdm(
                            total=total,
                            initial=have,
                            unit="B",
                            unit_scale=True,
                            unit_divisor=1024,
                            desc=dest.name,
                            leave=False,
                        )
                    elif bar is not None:
                        bar.reset(total=total)
                        bar.update(have)
                    with open(part, "ab" if have else "wb") as out:
                        while True:
                            block = resp.read(chunk_size)
                            if not block:
                                break
                            out.write(block)
                            if bar is not None:
                                bar.update(len(block))
                got = part.stat().st_size
                if total is None or got == total:
                    total = got
                    break
                raise DownloadError(f"connection closed after {got} of {total} bytes")
            except urllib.error.HTTPError as exc:
                if exc.code == 416 and part.exists():  # range past the end: we have it all
                    total = part.stat().st_size
                    break
                if 400 <= exc.code < 500:
                    raise DownloadError(f"{url}: HTTP {exc.code} {exc.reason}") from exc
                last_error = exc
            except (urllib.error.URLError, OSError, http.client.HTTPException, DownloadError) as exc:
                last_error = exc
                if isinstance(exc, urllib.error.URLError) and not part.exists():
                    # DNS failure / refused on the first try: offline, do not wait for retries
                    reason = getattr(exc, "reason", exc)
                    if isinstance(reason, OSError) and attempt >= 1:
                        raise DownloadError(f"{url}: {reason}") from exc
            attempt += 1
            if attempt > retries:
                raise DownloadError(f"{url}: gave up after {retries} retries: {last_error}")
            time.sleep(backoff * attempt)
    finally:
        if bar is not None:
            bar.close()
    size = part.stat().st_size
    if expected_size is not None and size != expected_size:
        raise DownloadError(f"{url}: got {size} bytes, expected {expected_size}")
    digest = sha256_file(part)
    if expected_sha256 and digest != expected_sha256.lower():
        bad = part.with_name(part.name + ".bad")
        os.replace(part, bad)
        raise DownloadError(f"{url}: sha256 {digest} does not match the expected {expected_sha256} (kept as {bad})")
    os.replace(part, dest)
    sidecar = dest.with_name(dest.name + ".json")
    tmp = sidecar.with_name(sidecar.name + ".tmp")
    tmp.write_text(
        json.dumps(
            {
                "url": url,
                "size": size,
                "sha256": digest,
                "downloaded_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            },
            indent=1,
        )
    )
    os.replace(tmp, sidecar)
    return dest
