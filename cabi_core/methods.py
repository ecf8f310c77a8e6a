"""The imagination methods' names: which exist, which take k, how a name is parsed and labelled.

A method name is a base method (``forward``, ``reverse``, ``bomi``, ``cabi``, ``ev``), or ``evK``
(e.g. ``ev20``): EV with its k fixed by the name. ``forward``, ``reverse`` and ``bomi`` keep every
sample (k = 100); ``cabi`` and ``ev`` keep the k % of each rollout step that scores best (k = 20 by
default). The canonical label of a configured method is its base name, except EV, which is
labelled with its k (``ev20``), as cells, tables and figures name it.
"""

from __future__ import annotations

from typing import Literal

Method = Literal["forward", "reverse", "bomi", "cabi", "ev"]
METHOD_NAMES: tuple[str, ...] = ("forward", "reverse", "bomi", "cabi", "ev")
KEEP_ALL_METHODS: tuple[str, ...] = ("forward", "reverse", "bomi")  # k = 100, not a setting
DEFAULT_KEEP_PERCENT = 20.0


def split_method(name: str) -> tuple[str, float | None]:
    """``'ev20'`` → ``('ev', 20.0)``, ``' CABI'`` → ``('cabi', None)``; ValueError for unknown names."""
    base = name.strip().lower()
    fixed_k: float | None = None
    if base.startswith("ev") and base[2:].replace(".", "", 1).isdigit():
        base, fixed_k = "ev", float(base[2:])
    if base not in METHOD_NAMES:
        raise ValueError(
            f"unknown imagination method {base!r}; choose from forward, reverse, bomi, cabi, ev, evK (e.g. ev20)"
        )
    return base, fixed_k


def takes_k(name: str) -> bool:
    """Whether k (``keep_percent``) is a free setting of this method name: ``cabi`` and ``ev``;
    not the keep-all methods, and not ``evK``, whose name fixes k."""
    base, fixed_k = split_method(name)
    return base not in KEEP_ALL_METHODS and fixed_k is None


def names_own_k(name: str) -> bool:
    """Whether the name fixes k itself (``evK``)."""
    return split_method(name)[1] is not None


def parse_method(name: str, keep_percent: float | None = None) -> dict:
    """A method name (and an optional k) as ``ImaginationConfig`` settings: ``method`` and, where
    known, ``keep_percent``. ValueError when an ``evK`` name and ``keep_percent`` disagree."""
    base, fixed_k = split_method(name)
    out: dict = {"method": base}
    if fixed_k is not None:
        if keep_percent is not None and keep_percent != fixed_k:
            raise ValueError(f"method ev{fixed_k:g} fixes k; it conflicts with keep_percent={keep_percent}")
        out["keep_percent"] = fixed_k
    elif keep_percent is not None:
        out["keep_percent"] = keep_percent
    return out


def method_label(method: str, keep_percent: float | None = None) -> str:
    """The canonical label of a configured method: ``ev`` with k = 20 → ``ev20``, others their name."""
    base, fixed_k = split_method(method)
    k = fixed_k if fixed_k is not None else keep_percent
    if base == "ev":
        return f"ev{(DEFAULT_KEEP_PERCENT if k is None else k):g}"
    return base
