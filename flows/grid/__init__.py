"""The grid: flow ``cabi`` over many cells, split by job.

- :mod:`~flows.grid.parameters`: :class:`GridParams`, the one schema; the flow's signature is
  generated from it, and so is the command line;
- :mod:`~flows.grid.catalog`: the named grids that ``deployments.register`` publishes;
- :mod:`~flows.grid.flow`: the flow ``cabi`` itself (``grid_flow``, entrypoint
  ``flows/grid/flow.py:grid_flow``);
- :mod:`~flows.grid.dispatch`: running the units inline or as runs of the cell deployments;
- :mod:`~flows.grid.progress`: what the grid collected, cells done / total and the ETA;
- :mod:`~flows.grid.publishing`: the score table, figures and artifacts;
- :mod:`~flows.grid.cli`: ``python -m flows.grid`` and ``--plan``.

Names are loaded when first asked for: ``deployments.register`` reads the catalog and the
parameters, which must not pull in the flow (the flow imports the cell flow, whose server check
imports the stack, which imports ``deployments.register``).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GridParams": "parameters",
    "GridError": "parameters",
    "can_stack": "parameters",
    "expand_datasets": "parameters",
    "known_dataset": "parameters",
    "DATASET_GROUPS": "parameters",
    "DATASET_CHOICES": "parameters",
    "GRID_DEPLOYMENTS": "catalog",
    "grid_flow": "flow",
    "run_grid": "flow",
    "grid_name": "flow",
    "GridProgress": "progress",
    "Outcome": "progress",
    "Publication": "publishing",
    "publish_scores": "publishing",
    "publish_figures": "publishing",
    "grid_curves": "publishing",
    "main": "cli",
    "print_plan": "cli",
    "build_parser": "cli",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'flows.grid' has no attribute {name!r}")
    return getattr(importlib.import_module(f"flows.grid.{_EXPORTS[name]}"), name)


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
