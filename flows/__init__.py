"""Prefect flows: they compose the tasks and are the command-line entry points.

Importing this package sets quiet, offline-friendly Prefect defaults (no telemetry calls to the
outside) unless the user already set them.
"""

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
