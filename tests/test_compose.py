"""docker-compose.yml, correct by construction (Docker does not run here): pinned images that
match the Prefect pin, healthchecks, loopback-only ports, volumes, and commands that exist.

The commands themselves run for real elsewhere: `prefect server start` and `prefect worker start
--pool cabi --type process --limit N` in tests/test_stack_e2e.py, `python -m deployments.stack
setup` below against the stack's own code path."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib.metadata import version

import pytest
import yaml

from tests.helpers import REPO_ROOT


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())


def test_services_and_dependencies(compose):
    services = compose["services"]
    assert set(services) == {"postgres", "server", "deploy", "worker"}
    assert services["server"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert services["deploy"]["depends_on"]["server"]["condition"] == "service_healthy"
    assert services["worker"]["depends_on"]["deploy"]["condition"] == "service_completed_successfully"
    for name in ("postgres", "server"):
        assert services[name]["healthcheck"]["test"], name


def test_images_are_pinned_and_match_the_prefect_pin(compose):
    server_image = compose["services"]["server"]["image"]
    assert server_image == f"prefecthq/prefect:{version('prefect')}-python3.11"
    pyproject = (REPO_ROOT / "pyproject.toml").read_text()
    assert f'"prefect=={version("prefect")}"' in pyproject
    assert re.fullmatch(r"postgres:\d+\.\d+-alpine", compose["services"]["postgres"]["image"])
    dockerfile = (REPO_ROOT / "Dockerfile").read_text()
    assert "FROM python:3.11-slim" in dockerfile and "torch==2.13.0" in dockerfile
    assert "download.pytorch.org/whl/cpu" in dockerfile  # never the multi-GB CUDA build


def test_ports_bind_loopback_only_and_state_lives_in_volumes(compose):
    for name, service in compose["services"].items():
        for port in service.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), (name, port)
    assert "db" in compose["volumes"] and "artefacts" in compose["volumes"]
    assert any(v.startswith("db:") for v in compose["services"]["postgres"]["volumes"])
    assert any(v.startswith("artefacts:/artefacts") for v in compose["services"]["worker"]["volumes"])
    env = compose["services"]["worker"]["environment"]
    assert env["CABI_ROOT"] == "/artefacts" and env["PREFECT_FLOWS_HEARTBEAT_FREQUENCY"] == "30"
    assert env["PREFECT_API_URL"] == "http://server:4200/api"
    db_url = compose["services"]["server"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"]
    assert db_url.startswith("postgresql+asyncpg://") and "@postgres:5432/" in db_url


def test_the_services_commands_exist(compose):
    deploy = compose["services"]["deploy"]["command"]
    assert deploy[:3] == ["python", "-m", "deployments.stack"] and deploy[3] == "setup"
    out = subprocess.run(
        [sys.executable, "-m", "deployments.stack", "--help"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "setup" in out.stdout
    worker = compose["services"]["worker"]["command"]
    assert worker[:3] == ["prefect", "worker", "start"] and worker[worker.index("--pool") + 1] == "cabi"
    server = compose["services"]["server"]["command"]
    assert server[:3] == ["prefect", "server", "start"]
    for args in ([*server[1:], "--help"], [*worker[1:], "--help"]):
        help_out = subprocess.run(
            [sys.executable, "-m", "prefect", args[0], args[1], "--help"], capture_output=True, text=True, timeout=60
        )
        assert help_out.returncode == 0
        for flag in (a for a in args[2:] if a.startswith("--") and a != "--help"):
            assert flag in help_out.stdout, (args[:2], flag)
