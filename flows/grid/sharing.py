"""Which of a grid's cells roll out once for one another.

Cells of one dataset and seed that fit the same models and differ only in what they keep of a
rollout (the k values of a sweep, CABI beside BOMI and EV-k: :func:`cabi_core.imagination.shares_rollouts`)
imagine from the very same rollout. A unit's run is told the others' imagination
(``imagine_with``), so whichever of them imagines first rolls out once, for the config whose
FIFO keeps the most rounds, and commits every buffer; the others find theirs Cached.
"""

from __future__ import annotations

from cabi_core.imagination import ImaginationConfig, rollout_signature
from cabi_core.pipeline.config import CellConfig
from cabi_core.pipeline.layout import digest


def rollout_key(cell: CellConfig) -> str | None:
    """Equal for cells that imagine from one rollout: dataset, seed, models and the rollout's
    signature; None for a cell that does not imagine."""
    im = cell.imagination
    if im is None:
        return None
    return digest(
        {
            "task": cell.task,
            "seed": cell.seed,
            "dynamics": cell.dynamics,
            "cvae": cell.cvae,
            "rollout": rollout_signature(im),
        }
    )


def imagine_with(unit: list[CellConfig], cells: list[CellConfig]) -> list[ImaginationConfig]:
    """The imagination of ``cells`` outside ``unit`` that every cell of ``unit`` shares its
    rollout with (one such cell for each of its seeds), in a stable order."""
    own = {c.imagination for c in unit}
    shared: set[ImaginationConfig] | None = None
    for member in unit:
        key = rollout_key(member)
        if key is None:
            return []
        mine = {c.imagination for c in cells if c.imagination is not None and rollout_key(c) == key}
        shared = mine if shared is None else shared & mine
    return sorted((shared or set()) - own, key=lambda im: (im.label, im.model_dump_json()))
