"""Prefect flows: they compose the tasks and are the command-line entry points.

Importing this package sets quiet, offline-friendly Prefect defaults (no telemetry calls to the
outside) unless the user already set them, and gives the temporary server a CLI starts 120 s to
come up instead of Prefect's 20: on a loaded 2-core machine (a grid beside a training run) it
measured over 20 s, and the command then died with "Timed out while attempting to connect to
ephemeral Prefect API server" before doing anything.
"""

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
