"""The C allocator kept from handing freed tensor memory back to the kernel during training.

A training step allocates and frees the same few-megabyte tensors (activations, bf16 weight
copies, gradients) every step. glibc's malloc serves allocations above its mmap threshold with a
fresh ``mmap`` and returns them with ``munmap`` on free, and trims the heap's free top back to the
kernel; either way the next step's tensor lands on new pages, and the kernel zeroes each 4 KiB
page on first touch. Measured on an Intel Xeon with AMX, one thread (torch 2.13): the paper-size
ensemble step took 700–1300 minor page faults per step, and two stacked 5-seed TD3_BC critics'
forward and backward ~1100 per call; with the settings below both take 0–10, and run 1.05–1.09×
(ensemble) and 1.3× (critics) faster. Results are unchanged: where memory comes from never
changes a computed value.

The cost is memory the process keeps after freeing it: at most ``TRIM_THRESHOLD`` of free heap
stays mapped, reused by the next step. Blocks of ``MMAP_THRESHOLD`` and more (whole datasets,
buffers) are still mapped and returned as before. Set ``CABI_KEEP_FREED_MEMORY=0`` to leave the
allocator as it was; :func:`allocator_settings` is recorded in every artefact's provenance.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed value on 64-bit; tensors below it come from the heap
TRIM_THRESHOLD = 1 << 30  # free heap top kept mapped up to this size
TOP_PAD = 64 << 20  # the heap grows by this much beyond each request, so it is extended rarely

_lock = threading.Lock()
_state: dict[str, object] | None = None


def keep_freed_memory() -> dict[str, object]:
    """Apply the settings once per process (later calls return what the first did)."""
    global _state
    with _lock:
        if _state is None:
            _state = _apply()
        return dict(_state)


def allocator_settings() -> dict[str, object]:
    """What this process's allocator runs with, for provenance (``{"tuned": False, ...}`` before
    :func:`keep_freed_memory` ran)."""
    with _lock:
        return dict(_state) if _state is not None else {"tuned": False, "why": "not applied in this process"}


def _apply() -> dict[str, object]:
    if os.environ.get("CABI_KEEP_FREED_MEMORY", "1").strip() == "0":
        return {"tuned": False, "why": "CABI_KEEP_FREED_MEMORY=0"}
    libc = _glibc()
    if libc is None:
        return {"tuned": False, "why": "not glibc malloc (mallopt unavailable)"}
    wanted = {
        "mmap_threshold": (_M_MMAP_THRESHOLD, MMAP_THRESHOLD),
        "trim_threshold": (_M_TRIM_THRESHOLD, TRIM_THRESHOLD),
        "top_pad": (_M_TOP_PAD, TOP_PAD),
    }
    applied = {name: int(value) for name, (param, value) in wanted.items() if libc.mallopt(param, value) == 1}
    if len(applied) < len(wanted):
        refused = sorted(set(wanted) - set(applied))
        return {"tuned": bool(applied), **applied, "why": f"mallopt refused {', '.join(refused)}"}
    return {"tuned": True, **applied}


def _glibc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
        libc.gnu_get_libc_version  # noqa: B018  (present only in glibc)
    except (OSError, AttributeError):
        return None
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    return libc
