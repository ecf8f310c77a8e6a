"""Roots on an object store (``s3://bucket/prefix``): how they are reached, checked and listed.

Credentials come from botocore's usual chain (``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``,
``AWS_PROFILE``, ``~/.aws``, an instance role) or, where ``AWS_ACCESS_KEY_ID`` is unset, from a
provider the orchestration layer registers (:func:`register_credentials`: ``tasks.storage``
reads a Prefect Secret block). The endpoint of an S3-compatible server (MinIO,
moto) is ``CABI_S3_ENDPOINT_URL`` when set, else whatever botocore reads itself
(``AWS_ENDPOINT_URL_S3``, then ``AWS_ENDPOINT_URL``), else AWS. Every consumer (zarr through
fsspec / s3fs, the leases through botocore) builds its client from one
:class:`ObjectStoreSettings`, so they never disagree on where the bucket is.

fsspec's listings cache is turned off: workers on other machines commit groups at any time, and
a cached listing would show a committed group as missing (and make it computed twice).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from functools import lru_cache
from pathlib import PurePosixPath
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError

OBJECT_SCHEMES = ("s3",)  # what the cross-host leases support; other fsspec URLs run without a lease


class RootError(ValueError):
    """A root that cannot be used as given: one line for the user."""


class Credentials(BaseModel):
    """Keys handed over by a provider (:func:`register_credentials`), e.g. a Prefect block."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    aws_access_key_id: str = Field(min_length=1)
    aws_secret_access_key: SecretStr
    aws_session_token: SecretStr | None = None
    endpoint_url: str | None = None

    def __hash__(self) -> int:  # settings are cache keys of the clients
        return hash((self.aws_access_key_id, self.aws_secret_access_key.get_secret_value(), self.endpoint_url))


CredentialsProvider = Callable[[], "Credentials | None"]
_providers: list[CredentialsProvider] = []


def register_credentials(provider: CredentialsProvider) -> None:
    """Add a source of credentials, asked (once per process) when ``AWS_ACCESS_KEY_ID`` is unset:
    how the orchestration layer hands over keys kept in its own store without this library
    knowing it."""
    if provider not in _providers:
        _providers.append(provider)
    provided_credentials.cache_clear()


@lru_cache(maxsize=1)
def provided_credentials() -> Credentials | None:
    """The first registered provider's credentials, or None (then botocore's chain applies)."""
    for provider in _providers:
        found = provider()
        if found is not None:
            return found
    return None


class ObjectStoreSettings(BaseModel):
    """How an ``s3://`` root is reached; read from the environment by :meth:`from_env`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    endpoint_url: str | None = Field(None, pattern=r"^https?://[^/\s]+", description="S3-compatible server")
    region: str | None = None
    credentials: Credentials | None = Field(None, description="None: botocore's own chain (environment, profile)")
    connect_timeout: float = Field(10.0, gt=0)
    read_timeout: float = Field(60.0, gt=0)
    max_attempts: int = Field(
        5, ge=1, description="botocore's retries per request after its first try (transient errors)"
    )

    @classmethod
    def from_env(cls) -> ObjectStoreSettings:
        """``CABI_S3_ENDPOINT_URL`` (or botocore's own ``AWS_ENDPOINT_URL_S3`` / ``AWS_ENDPOINT_URL``)
        and ``AWS_REGION`` / ``AWS_DEFAULT_REGION``; a malformed value is a :class:`RootError`."""
        env = os.environ
        provided = None if env.get("AWS_ACCESS_KEY_ID") else provided_credentials()
        endpoint = env.get("CABI_S3_ENDPOINT_URL") or env.get("AWS_ENDPOINT_URL_S3") or env.get("AWS_ENDPOINT_URL")
        endpoint = endpoint or (provided.endpoint_url if provided else None)
        try:
            return cls(
                endpoint_url=endpoint or None,
                region=env.get("AWS_REGION") or env.get("AWS_DEFAULT_REGION"),
                credentials=provided,
            )
        except ValidationError as err:
            raise RootError(f"S3 endpoint {endpoint!r} is not an http(s) URL ({err.errors()[0]['msg']})") from None

    def botocore_config(self, **overrides: Any) -> dict[str, Any]:
        """Keywords of ``botocore.config.Config``."""
        out: dict[str, Any] = {
            "connect_timeout": self.connect_timeout,
            "read_timeout": self.read_timeout,
            "retries": {"max_attempts": self.max_attempts, "mode": "standard"},
        }
        out.update(overrides)
        return out


def scheme(url: str) -> str:
    """``s3`` for ``s3://…``, ``file`` for local paths and ``file://`` URLs."""
    head, sep, _ = str(url).partition("://")
    return head.lower() if sep else "file"


def is_remote(url: str) -> bool:
    return scheme(url) != "file"


def split_url(url: str) -> tuple[str, str]:
    """(bucket, key prefix) of ``s3://bucket/prefix``."""
    rest = str(url).partition("://")[2]
    bucket, _, key = rest.partition("/")
    return bucket, key.strip("/")


def storage_options(url: str, settings: ObjectStoreSettings | None = None, **config: Any) -> dict[str, Any]:
    """fsspec keywords for ``url`` (empty for local paths and schemes other than s3)."""
    if scheme(url) != "s3":
        return {}
    settings = settings or ObjectStoreSettings.from_env()
    client: dict[str, Any] = {}
    if settings.endpoint_url:
        client["endpoint_url"] = settings.endpoint_url
    if settings.region:
        client["region_name"] = settings.region
    options: dict[str, Any] = {"use_listings_cache": False, "client_kwargs": client}
    options["config_kwargs"] = settings.botocore_config(**config)
    if settings.credentials:
        keys = settings.credentials
        options.update(key=keys.aws_access_key_id, secret=keys.aws_secret_access_key.get_secret_value())
        if keys.aws_session_token:
            options["token"] = keys.aws_session_token.get_secret_value()
    return options


@lru_cache(maxsize=8)
def _client(settings: ObjectStoreSettings) -> Any:
    # why: botocore only for s3 roots; a local root never imports it
    import botocore.config
    import botocore.session

    keys: dict[str, Any] = {}
    if settings.credentials:
        token = settings.credentials.aws_session_token
        keys = {
            "aws_access_key_id": settings.credentials.aws_access_key_id,
            "aws_secret_access_key": settings.credentials.aws_secret_access_key.get_secret_value(),
            "aws_session_token": token.get_secret_value() if token else None,
        }
    session = botocore.session.get_session()
    return session.create_client(
        "s3",
        endpoint_url=settings.endpoint_url,
        region_name=settings.region,
        config=botocore.config.Config(**settings.botocore_config()),
        **keys,
    )


def s3_client(settings: ObjectStoreSettings | None = None) -> Any:
    """A botocore S3 client (thread-safe, one per settings) for the leases' conditional requests."""
    return _client(settings or ObjectStoreSettings.from_env())


def filesystem(url: str, **config: Any) -> Any:
    """The fsspec filesystem of ``url`` with :func:`storage_options`."""
    import fsspec

    return fsspec.filesystem(scheme(url), **storage_options(url, **config))


def check_root(url: str) -> str:
    """Write and delete a probe object under ``url``; a :class:`RootError` saying what is wrong
    (no credentials, endpoint unreachable, no such bucket, access denied) instead of a traceback."""
    if scheme(url) != "s3":
        return url
    bucket, _ = split_url(url)
    if not bucket:
        raise RootError(f"artefact root {url!r} names no bucket (expected s3://BUCKET/PREFIX)")
    settings = ObjectStoreSettings.from_env()
    where = settings.endpoint_url or "AWS (no CABI_S3_ENDPOINT_URL / AWS_ENDPOINT_URL set)"
    fs = filesystem(url, connect_timeout=5, read_timeout=15, retries={"max_attempts": 2, "mode": "standard"})
    probe = f"{url.rstrip('/')}/.write-test-{uuid.uuid4().hex}"
    try:
        fs.pipe_file(probe, b"")
        fs.rm_file(probe)
    except Exception as err:
        raise RootError(f"artefact root {url}: {_explain(err, bucket, where)}") from None
    return url


def _explain(err: BaseException, bucket: str, where: str) -> str:
    name = type(err).__name__
    text = str(err)
    if "Credential" in name or "credentials" in text.lower():
        return (
            "no S3 credentials found: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE) "
            f"for the endpoint {where}"
        )
    if isinstance(err, FileNotFoundError) or "NoSuchBucket" in text:
        return f"bucket {bucket!r} does not exist at {where}"
    if isinstance(err, PermissionError) or "AccessDenied" in text or "Forbidden" in text:
        return f"access denied to bucket {bucket!r} at {where} ({text.splitlines()[0][:160]})"
    if "connect" in (name + text).lower() or isinstance(err, (ConnectionError, TimeoutError)):
        return f"cannot reach the S3 endpoint {where} ({name})"
    return f"{name}: {text.splitlines()[0][:200] if text else 'unreadable'} (endpoint {where})"


def explain(err: BaseException, bucket: str) -> str:
    """One line saying why a request to ``bucket`` failed (for errors outside :func:`check_root`)."""
    return _explain(err, bucket, _where())


def glob(root: str, pattern: str) -> list[str]:
    """``root/pattern`` matches, sorted, as URLs for a remote root (with the scheme)."""
    fs = filesystem(root)
    found = fs.glob(f"{root.rstrip('/')}/{pattern}")
    return sorted(f"{scheme(root)}://{p.partition('://')[2] or p}" for p in found)


def exists(url: str) -> bool:
    return bool(filesystem(url).exists(url))


class StorePath:
    """A store location under a local or remote root, with the few ``Path`` operations the
    reports use (``parent``, ``name``, ``stem``, ``/``, ``exists``); ``str`` gives the URL."""

    def __init__(self, url: str) -> None:
        self.scheme = scheme(url)
        self._path = PurePosixPath(url.partition("://")[2]) if self.scheme != "file" else PurePosixPath(url)

    @property
    def parent(self) -> StorePath:
        return StorePath(self._wrap(self._path.parent))

    @property
    def name(self) -> str:
        return self._path.name

    @property
    def stem(self) -> str:
        return self._path.stem

    def __truediv__(self, part: str) -> StorePath:
        return StorePath(self._wrap(self._path / part))

    def exists(self) -> bool:
        return exists(str(self)) if self.scheme != "file" else os.path.exists(str(self))

    def _wrap(self, path: PurePosixPath) -> str:
        return str(path) if self.scheme == "file" else f"{self.scheme}://{path}"

    def __str__(self) -> str:
        return self._wrap(self._path)

    def __repr__(self) -> str:
        return f"StorePath({str(self)!r})"

    def __lt__(self, other: StorePath) -> bool:
        return str(self) < str(other)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, StorePath) and str(self) == str(other)

    def __hash__(self) -> int:
        return hash(str(self))


def ensure_bucket(url: str) -> str:
    """Create the bucket of ``url`` if it is missing, then probe the root (:func:`check_root`)."""
    bucket, _ = split_url(url)
    if scheme(url) != "s3" or not bucket:
        raise RootError(f"{url!r} is not an s3://BUCKET/PREFIX root")
    try:
        s3_client().head_bucket(Bucket=bucket)
    except Exception as err:
        if _missing_bucket(err):
            region = ObjectStoreSettings.from_env().region
            where = (
                {"CreateBucketConfiguration": {"LocationConstraint": region}}
                if region not in (None, "us-east-1")
                else {}
            )
            _create_bucket(url, bucket, where)
        else:
            raise RootError(f"artefact root {url}: {_explain(err, bucket, _where())}") from None
    return check_root(url)


def _create_bucket(url: str, bucket: str, where: dict[str, Any]) -> None:
    try:
        s3_client().create_bucket(Bucket=bucket, **where)
    except Exception as err:
        if _code(err) in {"BucketAlreadyOwnedByYou"}:  # created meanwhile by another worker
            return
        raise RootError(
            f"artefact root {url}: bucket {bucket!r} cannot be created ({_explain(err, bucket, _where())})"
        ) from None


def _code(err: Exception) -> str:
    return str((getattr(err, "response", None) or {}).get("Error", {}).get("Code", ""))


def _missing_bucket(err: Exception) -> bool:
    return _code(err) in {"404", "NoSuchBucket", "NotFound"}


def _where() -> str:
    return ObjectStoreSettings.from_env().endpoint_url or "AWS"


def main(argv: list[str] | None = None) -> int:
    """``python -m cabi_core.storage.objectstore ensure-bucket|check [URL]`` (default ``$CABI_ROOT``):
    what the compose stack runs before its workers start."""
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m cabi_core.storage.objectstore", description=main.__doc__)
    p.add_argument("command", choices=["ensure-bucket", "check"])
    p.add_argument("url", nargs="?", default=os.environ.get("CABI_ROOT"))
    a = p.parse_args(argv)
    if not a.url:
        p.error("give the root's URL or set CABI_ROOT")
    try:
        print(ensure_bucket(a.url) if a.command == "ensure-bucket" else check_root(a.url))
    except RootError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
