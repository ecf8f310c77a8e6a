"""docker-compose.yml, correct by construction (Docker does not run here): pinned images that
match the Prefect pin, healthchecks, ports on loopback unless the publish address is set (and then
a warning in the server's log), the artefact root in the MinIO bucket, the datasets folder, a
.dockerignore that keeps the venv and runs out of the build context, and commands that exist.

The commands themselves run for real elsewhere: `prefect server start` and `prefect worker start
--pool cabi --type process --limit N` in tests/test_stack_e2e.py (the worker's API check in tests/test_stack_auth.py), `python -m deployments.stack
setup` below against the stack's own code path, the bucket step against a real S3-compatible
server in tests/test_object_store.py, the server's publish-address check below in sh."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
import yaml

from tests.helpers import REPO_ROOT


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())


def interpolate(value: str, env: dict[str, str] | None = None) -> str:
    """Compose's ``${NAME:-default}`` and ``$$`` as compose resolves them, with ``env`` set."""
    env = env or {}
    value = re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m.group(1)) or m.group(2), value)
    value = re.sub(r"\$\{(\w+)\}", lambda m: env.get(m.group(1), ""), value)
    return value.replace("$$", "$")


def test_services_and_dependencies(compose):
    services = compose["services"]
    assert set(services) == {"postgres", "server", "minio", "bucket", "deploy", "worker", "remote-worker"}
    assert services["server"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert services["deploy"]["depends_on"]["server"]["condition"] == "service_healthy"
    assert services["bucket"]["depends_on"]["minio"]["condition"] == "service_healthy"
    worker = services["worker"]["depends_on"]
    assert worker["deploy"]["condition"] == worker["bucket"]["condition"] == "service_completed_successfully"
    for name in ("postgres", "server", "minio"):
        assert services[name]["healthcheck"]["test"], name
    assert services["remote-worker"]["profiles"] == ["remote"]  # not started by a plain `up`


def test_images_are_pinned_and_match_the_prefect_pin(compose):
    server_image = compose["services"]["server"]["image"]
    assert server_image == f"prefecthq/prefect:{version('prefect')}-python3.11"
    pyproject = (REPO_ROOT / "pyproject.toml").read_text()
    assert f'"prefect=={version("prefect")}"' in pyproject
    assert re.fullmatch(r"postgres:\d+\.\d+-alpine", compose["services"]["postgres"]["image"])
    assert re.fullmatch(r"minio/minio:RELEASE\.\d{4}-\d\d-\d\dT\d\d-\d\d-\d\dZ", compose["services"]["minio"]["image"])
    dockerfile = (REPO_ROOT / "Dockerfile").read_text()
    assert "FROM python:3.11-slim" in dockerfile and "torch==2.13.0" in dockerfile
    assert "download.pytorch.org/whl/cpu" in dockerfile  # never the multi-GB CUDA build


def test_ports_bind_loopback_by_default_and_state_lives_in_volumes(compose):
    for name, service in compose["services"].items():
        for port in service.get("ports", []):
            assert interpolate(str(port)).startswith("127.0.0.1:"), (name, port)
            assert interpolate(str(port), {"CABI_PUBLISH_ADDRESS": "0.0.0.0"}).split(":")[0] in ("0.0.0.0", "127.0.0.1")
    assert {"db", "artefacts", "checkpoints"} <= set(compose["volumes"])
    assert any(v.startswith("db:") for v in compose["services"]["postgres"]["volumes"])
    assert "artefacts:/data" in compose["services"]["minio"]["volumes"]  # the bucket is the artefact root
    db_url = compose["services"]["server"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"]
    assert db_url.startswith("postgresql+asyncpg://") and "@postgres:5432/" in db_url


def test_the_workers_use_the_bucket_and_the_datasets_folder(compose):
    services = compose["services"]
    env = services["worker"]["environment"]
    assert interpolate(env["CABI_ROOT"]) == "s3://cabi/artefacts"
    assert env["AWS_ENDPOINT_URL"] == "http://minio:9000" and env["PREFECT_API_URL"] == "http://server:4200/api"
    assert env["PREFECT_FLOWS_HEARTBEAT_FREQUENCY"] == "30" and env["CABI_DATASET_DIR"] == "/datasets"
    minio = services["minio"]["environment"]
    assert interpolate(env["AWS_ACCESS_KEY_ID"]) == interpolate(minio["MINIO_ROOT_USER"])
    assert interpolate(env["AWS_SECRET_ACCESS_KEY"]) == interpolate(minio["MINIO_ROOT_PASSWORD"])
    assert len(interpolate(minio["MINIO_ROOT_PASSWORD"])) >= 8  # MinIO refuses shorter
    assert services["bucket"]["environment"] == env and services["deploy"]["environment"] == env
    mount = next(v for v in services["worker"]["volumes"] if v.endswith(":/datasets:ro"))
    assert (REPO_ROOT / interpolate(mount).split(":")[0]).is_dir()  # ./datasets exists (and is documented)
    assert (REPO_ROOT / "datasets" / "README.md").is_file()
    remote = services["remote-worker"]["environment"]
    assert interpolate(remote["PREFECT_API_URL"], {"CABI_SERVER_HOST": "10.0.0.5"}) == "http://10.0.0.5:4200/api"
    assert interpolate(remote["AWS_ENDPOINT_URL"], {"CABI_SERVER_HOST": "10.0.0.5"}) == "http://10.0.0.5:9000"


def server_script(compose) -> str:
    command = compose["services"]["server"]["command"]
    assert command[:2] == ["sh", "-c"]
    return interpolate(command[2])


OWN = {"CABI_API_AUTH_STRING": "ops:a-long-secret", "CABI_DB_PASSWORD": "db-secret", "CABI_S3_SECRET_KEY": "s3-secret"}


@pytest.mark.parametrize(
    "address, settings, refused",
    [
        ("127.0.0.1", {}, None),
        ("0.0.0.0", {}, "CABI_API_AUTH_STRING"),
        ("192.168.1.20", {**OWN, "CABI_API_AUTH_STRING": "ops"}, "CABI_API_AUTH_STRING"),
        ("192.168.1.20", {**OWN, "CABI_API_AUTH_STRING": "ops:admin"}, "CABI_API_AUTH_STRING"),
        ("192.168.1.20", {**OWN, "CABI_DB_PASSWORD": "prefect"}, "CABI_DB_PASSWORD"),
        ("192.168.1.20", {**OWN, "CABI_S3_SECRET_KEY": "cabi-secret"}, "CABI_S3_SECRET_KEY"),
        ("192.168.1.20", OWN, None),
        ("127.0.0.1", OWN, None),
    ],
)
def test_a_server_published_beyond_loopback_needs_auth_and_passwords_of_its_own(
    compose, tmp_path, address, settings, refused
):
    """The server's start script, run in sh with a stand-in ``prefect`` that records its
    arguments and the auth string it was given; the service's own defaults as compose fills them."""
    fake = tmp_path / "prefect"
    fake.write_text(
        f'#!/bin/sh\necho "$@" > {tmp_path}/args\necho "$PREFECT_SERVER_API_AUTH_STRING" > {tmp_path}/auth\n'
    )
    fake.chmod(0o755)
    service = {k: interpolate(str(v), settings) for k, v in compose["services"]["server"]["environment"].items()}
    env = {**os.environ, **service, "PATH": f"{tmp_path}:{os.environ['PATH']}", "CABI_PUBLISH_ADDRESS": address}
    out = subprocess.run(["sh", "-c", server_script(compose)], env=env, capture_output=True, text=True, timeout=30)
    if refused:
        assert out.returncode == 1 and refused in out.stderr and len(out.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "args").exists()  # nothing started
        return
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "args").read_text().split() == ["server", "start", "--host", "0.0.0.0", "--port", "4200"]
    assert (tmp_path / "auth").read_text().strip() == settings.get("CABI_API_AUTH_STRING", "")


def test_every_client_and_worker_sends_the_auth_string_and_workers_check_it_first(compose):
    shared = compose["x-cabi-env"]
    assert interpolate(shared["PREFECT_API_AUTH_STRING"], OWN) == OWN["CABI_API_AUTH_STRING"]
    for name in ("worker", "remote-worker"):
        assert compose["services"][name]["command"][:3] == ["python", "-m", "deployments.worker"]


def test_dockerignore_keeps_the_venv_and_runs_out_but_not_what_the_image_copies():
    ignored = [
        line.strip()
        for line in (REPO_ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and line[0] != "#"
    ]
    for heavy in (".venv", "runs", ".git", "datasets", ".cabi-stack"):
        assert heavy in ignored, heavy
    dockerfile = (REPO_ROOT / "Dockerfile").read_text().splitlines()
    copied = [source for line in dockerfile if line.startswith("COPY ") for source in line.split()[1:-1]]
    assert "cabi_core" in copied and "pyproject.toml" in copied
    for source in copied:
        assert Path(source).parts[0] not in ignored, source


def test_the_services_commands_exist(compose):
    deploy = compose["services"]["deploy"]["command"]
    assert deploy[:3] == ["python", "-m", "deployments.stack"] and deploy[3] == "setup"
    out = subprocess.run(
        [sys.executable, "-m", "deployments.stack", "--help"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "setup" in out.stdout
    bucket = compose["services"]["bucket"]["command"]
    out = subprocess.run(
        [sys.executable, *bucket[1:], "--help"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "ensure-bucket" in out.stdout
    worker = compose["services"]["worker"]["command"]
    assert worker == compose["services"]["remote-worker"]["command"]
    assert worker[:3] == ["python", "-m", "deployments.worker"] and worker[worker.index("--pool") + 1] == "cabi"
    out = subprocess.run(
        [sys.executable, *worker[1:], "--help"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and all(f in out.stdout for f in worker[3:] if f.startswith("--"))
    server = server_script(compose).split("exec ", 1)[1].split()
    assert server[:3] == ["prefect", "server", "start"]
    for args in ([*server[1:], "--help"],):
        help_out = subprocess.run(
            [sys.executable, "-m", "prefect", args[0], args[1], "--help"], capture_output=True, text=True, timeout=60
        )
        assert help_out.returncode == 0
        for flag in (a for a in args[2:] if a.startswith("--") and a != "--help"):
            assert flag in help_out.stdout, (args[:2], flag)


def test_the_servers_database_settings_are_the_local_postgres_paths(compose):
    """The compose server and `stack up --database postgres` give the server the same setting,
    the same driver, user and database; only host, port and password differ."""
    from deployments import postgres

    server_env = compose["services"]["server"]["environment"]
    compose_url = interpolate(server_env[postgres.DATABASE_URL_SETTING], {"CABI_DB_PASSWORD": "s3cret"})
    ours = postgres.connection_url("postgres", 5432, "s3cret")
    assert compose_url == ours
    db = compose["services"]["postgres"]["environment"]
    assert (db["POSTGRES_USER"], db["POSTGRES_DB"]) == (postgres.USER, postgres.DATABASE)
    assert postgres.redacted(ours) == "postgresql+asyncpg://prefect:***@postgres:5432/prefect"
