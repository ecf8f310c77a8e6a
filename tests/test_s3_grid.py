"""A dispatch grid on an s3:// root, on two workers that share nothing but the Prefect server and
the bucket (slow: about 4 minutes on 2 cores, `-m slow`).

The S3-compatible server is moto's, started here on 127.0.0.1 with a versioned bucket, so every
write of a group's ``zarr.json`` is kept and the commits of each group can be counted. Each
worker has its own Prefect home, HOME, TMPDIR, cache and checkpoint folder, as two hosts would.

1. The grid (three quick RiskWorld cells of one seed: cabi, bomi and forward share the dataset,
   the forward models and, for two of them, the backward ones, so their runs race for groups) is
   started; as soon as a worker's run holds the lease of a model, imagination or training stage,
   that worker and its runs are SIGKILLed, and so is the grid's own process.
2. A re-triggered grid finishes the work on the surviving worker (runs the killed worker left
   Running are marked Crashed after ``lost_seconds`` and created again).
3. Every stage group was committed exactly once (the distinct commit tokens among its
   ``zarr.json`` versions), the killed stage included; the groups' paths, inputs and array
   checksums equal those of the same grid run on a local root (by the surviving worker); the
   report reads the bucket.
"""

from __future__ import annotations

import importlib.util
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deployments import stack
from deployments.register import POOL
from tests.helpers import CLI_TINY, REPO_ROOT, S3Server, cli_env, last_json

pytestmark = pytest.mark.slow

BUCKET, PREFIX = "cabi-grid", "grid"
ROOT = f"s3://{BUCKET}/{PREFIX}"
GRID = ["--datasets", "riskworld-random", "--seeds", "0", "--methods", "cabi", "bomi", "forward"]
GRID += ["--preset", "quick", *CLI_TINY, "--poll-seconds", "2"]
LONG_STAGES = ("dynamics-", "cvae-", "imagine-", "train-")
LOST = 45  # Prefect's heartbeats are 30 s at the most frequent


def load_checksums_tool():
    spec = importlib.util.spec_from_file_location("store_checksums", REPO_ROOT / "benchmarks" / "store_checksums.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def world(tmp_path):
    """moto, a Prefect server with the deployments, and two 'hosts' with a worker each."""
    s3 = S3Server(tmp_path / "moto.log")
    s3.bucket(BUCKET, versioned=True)
    server_state = tmp_path / "server"
    workers: dict[int, int] = {}
    try:
        record = stack.up(server_state, port=None, workers=0)
        for i in (0, 1):
            host = tmp_path / f"host{i}"
            env = {
                **s3.env(),
                "HOME": str(host / "home"),
                "TMPDIR": str(host / "tmp"),
                "XDG_CACHE_HOME": str(host / "cache"),
                "CABI_CHECKPOINT_DIR": str(host / "checkpoints"),
                "CABI_DOWNLOAD": "0",
                "PREFECT_WORKER_QUERY_SECONDS": "2",
            }
            for folder in ("home", "tmp"):
                (host / folder).mkdir(parents=True)
            workers[i] = stack.start_worker(host, record["api_url"], POOL, i, env, limit=2)
        yield s3, record, workers, tmp_path
    finally:
        for pid in workers.values():
            stack.stop_pid(pid)
        stack.down(server_state)
        s3.stop()


def grid_command(root: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "flows.grid", *GRID, "--root", root, *extra]


def submitter_env(s3: S3Server, api_url: str, home: Path) -> dict[str, str]:
    home.mkdir(parents=True, exist_ok=True)
    return {**cli_env(home, api_url), **s3.env()}


def lease_holders(s3: S3Server) -> dict[str, int]:
    """lease key → holder pid of every stage lease in the bucket now."""
    client = s3.client()
    listed = client.list_objects_v2(Bucket=BUCKET, Prefix=f"{PREFIX}/riskworld-random/locks/")
    out = {}
    for item in listed.get("Contents", []):
        try:
            body = client.get_object(Bucket=BUCKET, Key=item["Key"])["Body"].read()
            out[item["Key"]] = int(json.loads(body)["pid"])
        except Exception:  # released between the listing and the read
            continue
    return out


def kill_a_worker_mid_stage(s3: S3Server, workers: dict[int, int], timeout: float = 400) -> tuple[int, str]:
    """SIGKILL the first worker (and its runs) seen holding the lease of a model, imagination or
    training stage; (worker, lease key)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for key, pid in lease_holders(s3).items():
            if not key.rsplit("/", 1)[-1].startswith(LONG_STAGES):  # a stage with work to lose
                continue
            for index, worker in workers.items():
                if pid in stack.descendants(worker):
                    stack.kill_tree(worker, signal.SIGKILL)
                    return index, key
        time.sleep(0.5)
    raise TimeoutError("no worker's run took a stage lease")


def commits_per_group(s3: S3Server) -> dict[str, int]:
    """Stage group → its commits: the distinct commit tokens among the versions of its zarr.json
    that say complete: true (zarr rewrites a group's metadata more than once per commit, and each
    commit draws a fresh token)."""
    client = s3.client()
    tokens: dict[str, set[str]] = {}
    pages = client.get_paginator("list_object_versions").paginate(Bucket=BUCKET, Prefix=f"{PREFIX}/")
    for page in pages:
        for version in page.get("Versions", []):
            parts = version["Key"].removeprefix(f"{PREFIX}/").split("/")
            # <dataset>/<store>.zarr/<stage>/<slot>/zarr.json
            if len(parts) != 5 or parts[-1] != "zarr.json" or parts[2] == "results":
                continue
            body = client.get_object(Bucket=BUCKET, Key=version["Key"], VersionId=version["VersionId"])["Body"]
            attrs = json.loads(body.read()).get("attributes", {})
            seen = tokens.setdefault("/".join(parts[:4]), set())
            if attrs.get("complete") is True:
                seen.add(attrs["token"])
    return {group: len(found) for group, found in sorted(tokens.items())}


def _lease_name(group: str) -> str:
    """``<dataset>/<store>.zarr/<stage>/<slot>`` → its lease's file name ``<stage>-<slot>.lease``."""
    return "-".join(group.split("/")[2:4]) + ".lease"


def mirror(s3: S3Server, into: Path) -> Path:
    """The bucket's root copied to a local folder, for the local checksum tool."""
    client = s3.client()
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=f"{PREFIX}/"):
        for item in page.get("Contents", []):
            target = into / item["Key"].removeprefix(f"{PREFIX}/")
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(client.get_object(Bucket=BUCKET, Key=item["Key"])["Body"].read())
    return into


def test_two_workers_share_a_grid_through_the_bucket(world):
    s3, record, workers, tmp = world
    api_url, t0 = record["api_url"], time.monotonic()
    env = submitter_env(s3, api_url, tmp / "submitter")
    with open(tmp / "grid-1.log", "wb") as log:
        first = subprocess.Popen(
            grid_command(ROOT, "--mode", "dispatch"),
            cwd=REPO_ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        killed, lease_key = kill_a_worker_mid_stage(s3, workers)
    finally:
        stack.kill_tree(first.pid, signal.SIGKILL)
        first.wait(timeout=30)
    killed_at = time.monotonic() - t0
    stack.stop_pid(workers.pop(killed), timeout=5)  # reaped now; the fixture stops the survivor
    time.sleep(LOST + 5)  # the killed runs' last heartbeat is then older than lost_seconds

    again = subprocess.run(
        grid_command(ROOT, "--mode", "dispatch", "--lost-seconds", str(LOST), "--stuck-seconds", "30"),
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert last_json(again.stdout)["cells"] == 3
    s3_done = time.monotonic() - t0

    commits = commits_per_group(s3)
    assert commits and set(commits.values()) == {1}, commits
    store_name, lease_name = lease_key.split("/")[-2:]  # <dataset>/locks/<store>/<stage>-<slot>.lease
    killed_group = [g for g in commits if g.split("/")[1] == f"{store_name}.zarr" and lease_name == _lease_name(g)]
    assert killed_group, (lease_key, commits)  # the killed stage was computed again, and committed once

    local = subprocess.run(
        # dispatch too: inline cells are threads of one process, whose global torch generator
        # two learners training at once would share
        grid_command(str(tmp / "local-root"), "--mode", "dispatch"),
        cwd=REPO_ROOT,
        env=submitter_env(s3, api_url, tmp / "local-submitter"),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert local.returncode == 0, local.stderr[-3000:]
    tool = load_checksums_tool()
    (tmp / "s3.json").write_text(json.dumps(tool.committed_groups(mirror(s3, tmp / "mirror"))))
    (tmp / "local.json").write_text(json.dumps(tool.committed_groups(tmp / "local-root")))
    assert tool.compare(tmp / "s3.json", tmp / "local.json") == 0
    groups = len(json.loads((tmp / "s3.json").read_text()))

    report = subprocess.run(
        [sys.executable, "-m", "flows.report", "--root", ROOT, "--out", str(tmp / "report")],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert report.returncode == 0, report.stderr[-3000:]
    assert len((tmp / "report" / "cells.csv").read_text().strip().splitlines()) == 4  # header + 3 cells

    logs = "".join((tmp / f"host{i}" / "logs" / f"worker-{i}.log").read_text(errors="replace") for i in (0, 1))
    print(
        json.dumps(
            {
                "commits_per_group": commits,
                "killed_worker": killed,
                "killed_holding": lease_key,
                "killed_after_s": round(killed_at, 1),
                "lease_waits": logs.count("waiting for s3://"),
                "lease_take_overs": logs.count("taking over the stale lease"),
                "s3_grid_done_after_s": round(s3_done, 1),
                "groups_compared_with_local_root": groups,
                "checksums_equal": True,
                "total_s": round(time.monotonic() - t0, 1),
            },
            indent=1,
        )
    )
