"""An s3:// root on a real S3-compatible server (moto's server mode on 127.0.0.1, started and
stopped here): the store's commit protocol, the cross-host lease on conditional writes (mutual
exclusion between processes, expiry, take-over, release), and one-line errors for a bucket that
cannot be used."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time
import uuid

import numpy as np
import pytest

from cabi_core import processes
from cabi_core.storage import objectstore, s3lease, store
from cabi_core.storage.lease import LeaseLost, stage_lease
from tests.helpers import REPO_ROOT, S3Server, cli_env


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    server = S3Server(tmp_path_factory.mktemp("moto") / "moto.log")
    server.bucket("cabi-test")
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def root(s3, monkeypatch) -> str:
    for name, value in s3.env().items():
        monkeypatch.setenv(name, value)
    return f"s3://cabi-test/{uuid.uuid4().hex[:8]}"


def test_a_group_commits_and_verifies_on_the_object_store(root):
    path = f"{root}/riskworld-random/seed0.zarr"
    group = store.begin_group(store.open_root(path), "dynamics-forward/abc")
    store.write_arrays(group, {"w": np.arange(12.0).reshape(3, 4)})
    token = store.commit_stage(group, "k1", {"summary": {}})
    reread = store.open_root(path, mode="r")
    assert store.committed_token(reread, "dynamics-forward/abc", "k1", verify=True) == token
    assert store.committed_token(reread, "dynamics-forward/abc", "k2") is None
    assert objectstore.glob(root, "*/seed*.zarr") == [path]


def test_a_group_committed_elsewhere_is_seen_at_once(root):
    """No listings cache: a group another machine commits is found by the next look."""
    path = f"{root}/ds/seed0.zarr"
    reader = store.open_root(path)
    assert store.committed_token(reader, "stage/slot", "k") is None
    group = store.begin_group(store.open_root(path), "stage/slot")
    token = store.commit_stage(group, "k", {})
    assert store.committed_token(store.open_root(path), "stage/slot", "k") == token


def test_the_lease_lives_beside_the_store():
    url = s3lease.lease_url("s3://b/p/hopper-medium/seed0.zarr", "dynamics-forward/abc")
    assert url == "s3://b/p/hopper-medium/locks/seed0/dynamics-forward-abc.lease"


def test_a_second_taker_waits_and_the_holder_beats(root):
    store_url, events = f"{root}/ds/seed0.zarr", []

    def second():
        with stage_lease(store_url, "g/1", poll=0.1):
            events.append("second in")

    with stage_lease(store_url, "g/1", heartbeat=0.3) as held:
        url = held.where
        lease = s3lease.ObjectLease(str(url))
        first = lease.look()
        t = threading.Thread(target=second)
        t.start()
        time.sleep(1.5)
        assert lease.look().etag != first.etag  # heartbeats rewrote it
        events.append("first out")
    t.join(10)
    assert events == ["first out", "second in"]
    assert s3lease.ObjectLease(str(url)).look() is None  # released


def test_a_lease_without_heartbeats_from_another_machine_is_taken_over(root):
    url = s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/2")
    other = s3lease.ObjectLease(url)
    body = json.dumps({"host": "elsewhere", "machine": "elsewhere|boot|pid:[1]", "pid": 1}).encode()
    other.client.put_object(Bucket=other.bucket, Key=other.key, Body=body)
    started = time.monotonic()
    with s3lease.object_lease(url, stale_after=2, poll=0.2):
        assert s3lease.ObjectLease(url).look().holder["pid"] == os.getpid()
        assert time.monotonic() - started >= 2  # not before it went stale (server time)


def test_a_dead_holder_on_this_machine_is_taken_over_at_once(root):
    url = s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/3")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lease = s3lease.ObjectLease(url)
    holder = {"host": "me", "machine": processes.machine_id(), "pid": int(dead.stdout)}
    lease.client.put_object(Bucket=lease.bucket, Key=lease.key, Body=json.dumps(holder).encode())
    started = time.monotonic()
    with s3lease.object_lease(url, stale_after=3600):
        pass
    assert time.monotonic() - started < 5


def test_a_holder_taken_over_never_deletes_the_new_holders_lease(root):
    url = s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/4")
    old = s3lease.ObjectLease(url)
    assert old.try_take()
    new = s3lease.ObjectLease(url)
    assert not new.try_take()
    assert new.take_over(new.look())  # as a waiter does once it judged the lease stale
    old.release()  # If-Match on its own ETag: refused
    assert new.look().etag == new.etag
    assert not old.beat()  # and its heartbeat says the lease is gone


RACE = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from cabi_core.storage import store
    from cabi_core.storage.lease import stage_lease
    path, name = sys.argv[1], "stage/slot"
    with stage_lease(path, name, poll=0.1):
        root = store.open_root(path)
        if store.committed_token(root, name, "k") is not None:
            print("reused")
        else:
            group = store.begin_group(root, name)
            time.sleep(1.0)
            store.write_arrays(group, {"x": np.arange(10)})
            store.commit_stage(group, "k", {})
            print("computed")
    """
)


def test_processes_racing_for_one_group_compute_it_once(root, s3, tmp_path):
    env = {**cli_env(tmp_path), **s3.env()}
    path = f"{root}/ds/seed0.zarr"
    procs = [
        subprocess.Popen([sys.executable, "-c", RACE, path], cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    outs = sorted(p.communicate(timeout=120)[0].strip() for p in procs)
    assert outs == ["computed", "reused", "reused"], outs


@pytest.mark.parametrize(
    "case, expected",
    [
        ("no-bucket", "bucket 'no-such-bucket' does not exist"),
        ("no-credentials", "no S3 credentials found"),
        ("unreachable", "cannot reach the S3 endpoint http://127.0.0.1:9"),
    ],
)
def test_an_unusable_bucket_is_one_line_and_exit_2(s3, tmp_path, case, expected):
    env = {**cli_env(tmp_path), **s3.env()}
    url = "s3://cabi-test/x"
    if case == "no-bucket":
        url = "s3://no-such-bucket/x"
    elif case == "no-credentials":
        env.pop("AWS_ACCESS_KEY_ID")
        env.pop("AWS_SECRET_ACCESS_KEY")
    else:
        env["AWS_ENDPOINT_URL"] = "http://127.0.0.1:9"
    out = subprocess.run(
        [sys.executable, "-m", "flows.grid", "--datasets", "riskworld-random", "--plan", "--root", url],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr[-2000:]
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith(f"error: artefact root {url}: ") and expected in line, line


def test_a_malformed_endpoint_setting_is_refused(monkeypatch):
    monkeypatch.setenv("CABI_S3_ENDPOINT_URL", "not a url")
    with pytest.raises(objectstore.RootError, match="not an http"):
        objectstore.ObjectStoreSettings.from_env()


def test_credentials_from_a_prefect_secret_block(s3, root, monkeypatch, prefect_harness):
    """Workers given only the block's name (no keys in their environment) reach the bucket."""
    from prefect.blocks.system import Secret

    from tasks import storage

    Secret(value={"aws_access_key_id": "testing", "aws_secret_access_key": "testing"}).save(
        "cabi-s3-test", overwrite=True
    )
    monkeypatch.delenv("AWS_ACCESS_KEY_ID")
    monkeypatch.delenv("AWS_SECRET_ACCESS_KEY")
    monkeypatch.setenv(storage.BLOCK_VARIABLE, "cabi-s3-test")
    objectstore.provided_credentials.cache_clear()
    try:
        assert objectstore.check_root(root) == root
        with stage_lease(f"{root}/ds/seed0.zarr", "g/5"):
            pass
        monkeypatch.setenv(storage.BLOCK_VARIABLE, "no-such-block")
        objectstore.provided_credentials.cache_clear()
        with pytest.raises(objectstore.RootError, match="no-such-block: the Secret block cannot be read"):
            objectstore.check_root(root)
    finally:
        objectstore.provided_credentials.cache_clear()


def _client_error(code: str, status: int, operation: str = "PutObject") -> Exception:
    from botocore.exceptions import ClientError

    return ClientError({"Error": {"Code": code}, "ResponseMetadata": {"HTTPStatusCode": status}}, operation)


def test_a_holder_taken_over_is_told_before_it_commits(root):
    store_url = f"{root}/ds/seed0.zarr"
    with stage_lease(store_url, "g/6", heartbeat=0.1) as held:
        thief = s3lease.ObjectLease(str(held.where))
        assert thief.take_over(thief.look())  # as a waiter that judged us stale does
        assert held.lost.wait(5)  # the heartbeat's If-Match now fails: it says so
        with pytest.raises(LeaseLost, match=r"stage group g/6: lease s3://.* lost .*took it over"):
            held.ensure_held()
    assert thief.look().etag == thief.etag  # our release left the new holder's lease alone


def test_a_takeover_since_the_last_beat_is_seen_by_the_check_itself(root):
    with stage_lease(f"{root}/ds/seed0.zarr", "g/7", heartbeat=60) as held:
        thief = s3lease.ObjectLease(str(held.where))
        assert thief.take_over(thief.look())
        with pytest.raises(LeaseLost, match="took it over"):
            held.ensure_held()


def test_heartbeats_that_keep_failing_lose_the_lease_before_it_goes_stale(root, monkeypatch):
    url = s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/8")
    with s3lease.object_lease(url, heartbeat=0.1, stale_after=0.6) as held:  # silent for 0.4 s at most
        monkeypatch.setattr(s3lease.ObjectLease, "beat", lambda self: (_ for _ in ()).throw(OSError("down")))
        assert held.lost.wait(5)
        with pytest.raises(LeaseLost, match="no heartbeat succeeded"):
            held.ensure_held()


def test_a_held_object_lease_passes_the_check(root):
    with stage_lease(f"{root}/ds/seed0.zarr", "g/9", heartbeat=0.1) as held:
        time.sleep(0.4)
        held.ensure_held()


class _LostReply:
    """A client whose PUT reaches the server but whose reply is lost: what botocore's retry
    then sees (412: our own write changed the ETag) or a timeout after its last try."""

    def __init__(self, client, error):
        self._client, self.error = client, error

    def put_object(self, **kwargs):
        self._client.put_object(**kwargs)
        raise self.error

    def __getattr__(self, name):
        return getattr(self._client, name)


@pytest.mark.parametrize("error", ["412", "timeout"])
def test_a_beat_whose_reply_was_lost_keeps_the_lease(root, error):
    from botocore.exceptions import ReadTimeoutError

    lease = s3lease.ObjectLease(s3lease.lease_url(f"{root}/ds/seed0.zarr", f"g/10-{error}"))
    assert lease.try_take()
    real = lease.client
    failure = _client_error("PreconditionFailed", 412) if error == "412" else ReadTimeoutError(endpoint_url="x")
    lease.client = _LostReply(real, failure)
    assert lease.beat()  # our own write: not a takeover
    assert lease.etag == lease.look().etag
    lease.client = real
    assert lease.beat()  # and the next beat's If-Match is right
    lease.release()
    assert lease.look() is None


def test_a_take_whose_reply_was_lost_is_ours(root):
    lease = s3lease.ObjectLease(s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/11"))
    lease.client = _LostReply(lease.client, _client_error("PreconditionFailed", 412))
    assert lease.try_take()
    assert lease.etag == lease.look().etag


def test_one_lease_request_is_bounded_well_below_stale_after(root):
    config = s3lease.ObjectLease(s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/12")).client.meta.config
    worst = config.retries["total_max_attempts"] * (config.connect_timeout + config.read_timeout)
    assert worst == s3lease.MAX_REQUEST_S and worst < 90 / 4


def test_a_release_after_a_beat_we_did_not_see_land_still_deletes(root):
    lease = s3lease.ObjectLease(s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/13"))
    assert lease.try_take()
    seen_by_us = lease.etag
    assert lease.beat()  # it landed, but as if its reply had not reached us yet
    lease.etag = seen_by_us
    lease.release()
    assert lease.look() is None  # not left to expire


def test_a_failing_fallback_release_never_hides_the_blocks_error(root, monkeypatch):
    url = s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/14")
    client = s3lease.ObjectLease(url).client  # shared by every lease of these settings
    with pytest.raises(ValueError, match="the block's own"), s3lease.object_lease(url, heartbeat=60):
        monkeypatch.setattr(
            client, "delete_object", lambda **kw: (_ for _ in ()).throw(_client_error("NotImplemented", 501))
        )
        monkeypatch.setattr(
            client, "get_object", lambda **kw: (_ for _ in ()).throw(_client_error("InternalError", 500))
        )
        raise ValueError("the block's own")


@pytest.mark.parametrize("body", [b"[1, 2]", b'{"pid": "x", "machine": "MACHINE"}', b"not json"])
def test_a_malformed_lease_object_is_taken_over_after_expiry(root, body):
    url = s3lease.lease_url(f"{root}/ds/seed0.zarr", "g/15")
    other = s3lease.ObjectLease(url)
    body = body.replace(b"MACHINE", processes.machine_id().encode())
    other.client.put_object(Bucket=other.bucket, Key=other.key, Body=body)
    started = time.monotonic()
    with s3lease.object_lease(url, stale_after=1, poll=0.2):
        assert time.monotonic() - started >= 1
    assert other.look() is None


def test_a_lease_in_a_missing_bucket_is_one_line(s3, monkeypatch):
    for name, value in s3.env().items():
        monkeypatch.setenv(name, value)
    with pytest.raises(s3lease.ObjectLeaseError) as err, s3lease.object_lease("s3://no-such-bucket/locks/x.lease"):
        pass
    (line,) = str(err.value).splitlines()
    assert line.startswith("lease s3://no-such-bucket/locks/x.lease: bucket 'no-such-bucket' does not exist")


def test_a_bucket_that_cannot_be_created_is_one_line_and_exit_2(s3, monkeypatch, capsys):
    for name, value in s3.env().items():
        monkeypatch.setenv(name, value)
    client = objectstore.s3_client()
    monkeypatch.setattr(
        client, "create_bucket", lambda **kw: (_ for _ in ()).throw(_client_error("AccessDenied", 403, "CreateBucket"))
    )
    assert objectstore.main(["ensure-bucket", "s3://not-there-yet/x"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: artefact root s3://not-there-yet/x: bucket 'not-there-yet' cannot be created")
    assert "AccessDenied" in line or "access denied" in line
