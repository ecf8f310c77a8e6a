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

from cabi_core.pipeline import objectstore, s3lease, store
from cabi_core.pipeline.lease import stage_lease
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

    with stage_lease(store_url, "g/1", heartbeat=0.3) as url:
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
    holder = {"host": "me", "machine": s3lease.machine_id(), "pid": int(dead.stdout)}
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
    from cabi_core.pipeline import store
    from cabi_core.pipeline.lease import stage_lease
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
