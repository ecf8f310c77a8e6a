"""Deterministic fault injection for the kill-anywhere tests.

``CABI_FAULT_AT=<point>:<n>`` makes the process SIGKILL itself the n-th time it reaches the named
point (1-based); unset, every call is one dictionary lookup. Points: ``begin`` (a stage's group
wiped), ``array`` (one array written), ``commit`` (arrays and checksums done, the committing attrs
update not yet written), ``checkpoint`` (the temporary checkpoint file written, not yet renamed),
``update`` (one learner update). Never set it outside tests.
"""

from __future__ import annotations

import os
import signal
from collections import Counter

_SPEC = os.environ.get("CABI_FAULT_AT", "")
_POINT, _, _N = _SPEC.partition(":")
_HITS: Counter[str] = Counter()


def fault_point(name: str) -> None:
    if not _POINT or name != _POINT:
        return
    _HITS[name] += 1
    if _HITS[name] == int(_N or 1):
        os.kill(os.getpid(), signal.SIGKILL)
