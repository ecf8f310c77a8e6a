"""A tqdm progress bar with an ``update_to`` that sets the absolute position and the postfix."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from tqdm.auto import tqdm


class Bar(tqdm):
    def update_to(self, n: int, **postfix: str) -> None:
        self.update(n - self.n)
        if postfix:
            self.set_postfix(postfix, refresh=False)


@contextmanager
def progress_bar(total: int | None, desc: str, unit: str = "it") -> Iterator[Bar]:
    """Shown on a terminal, silent in CI logs (``CABI_PROGRESS=1`` forces it on)."""
    disable = not (sys.stderr.isatty() or os.environ.get("CABI_PROGRESS") == "1")
    with Bar(total=total, desc=desc, unit=unit, disable=disable, dynamic_ncols=True, leave=False) as bar:
        yield bar
