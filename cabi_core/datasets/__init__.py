"""Datasets: the registry of the paper's 27 D4RL sets, readers, locating/fetching, rebuilding.

Entry point: :func:`load_dataset` (``name`` as in the paper, e.g. ``'hopper-medium'``, or a D4RL
id ``'hopper-medium-v0'``) → :class:`LoadedDataset` whose ``transitions`` follow
``d4rl.qlearning_dataset``'s semantics.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cabi_core.datasets.d4rl import implied_timeouts, qlearning_transitions, read_d4rl_file
from cabi_core.datasets.errors import (
    DatasetError,
    DatasetFormatError,
    DatasetNotFoundError,
    DownloadError,
)
from cabi_core.datasets.locate import file_identity, locate
from cabi_core.datasets.minari import read_minari_metadata, read_minari_transitions
from cabi_core.datasets.registry import (
    PAPER_DATASETS,
    DatasetSpec,
    all_specs,
    get_spec,
    normalized_score,
)
from cabi_core.transitions import FIELDS, Transitions

__all__ = [
    "PAPER_DATASETS",
    "DatasetError",
    "DatasetFormatError",
    "DatasetNotFoundError",
    "DatasetSpec",
    "DownloadError",
    "LoadedDataset",
    "all_specs",
    "describe",
    "get_spec",
    "load_dataset",
    "normalized_score",
]

SOURCES = ("d4rl-file", "minari", "rebuilt", "generated")


@dataclass
class LoadedDataset:
    """A dataset ready for training.

    ``source`` is one of 'd4rl-file', 'minari', 'rebuilt', 'generated'; ``path`` the file read
    (None when generated). ``episode_returns`` are per-episode reward sums over the stored rows,
    episodes split at terminals or timeouts (D4RL's ``sequence_dataset`` episodes).
    """

    spec: DatasetSpec
    transitions: Transitions
    source: str
    path: Path | None
    episode_returns: np.ndarray
    rows: int = 0  # rows in the file (before qlearning_dataset's dropping)
    raw_terminals: int = 0
    raw_timeouts: int = 0
    episode_lengths: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    metadata: dict[str, Any] = field(default_factory=dict)
    found_by: str = ""
    #: returns of episodes split only at terminals (e.g. Adroit human: the 25 whole demos)
    terminal_split_returns: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def name(self) -> str:
        return self.spec.name

    def normalized_returns(self) -> np.ndarray:
        return np.asarray(self.spec.normalized_score(self.episode_returns))


def _is_rebuilt(metadata: dict) -> bool:
    return "cabi_recipe" in metadata


def _load_generated(spec: DatasetSpec, seed: int) -> LoadedDataset:
    # why: gymnasium (the RiskWorld env) only for the generated dataset
    from cabi_core.datasets import riskworld

    tr = riskworld.collect_random_dataset(seed=seed)
    ep = np.asarray(tr.extras.get("episode", np.zeros(len(tr), dtype=np.int64)))
    _, inverse = np.unique(ep, return_inverse=True)
    returns = np.bincount(inverse, weights=tr.rewards.astype(np.float64))
    return _loaded_transitions(
        spec,
        tr,
        returns,
        np.bincount(inverse),
        source="generated",
        path=None,
        metadata={"cabi_recipe": "riskworld-random", "seed": seed},
        found_by="generated",
    )


def _loaded_transitions(
    spec: DatasetSpec,
    tr: Transitions,
    returns: np.ndarray,
    lengths: np.ndarray,
    *,
    source: str,
    path: Path | None,
    metadata: dict,
    found_by: str,
) -> LoadedDataset:
    """A dataset read straight as transitions (generated, Minari), with its episodes' returns and
    lengths; the same returns stand for the terminal-split ones (these readers split only one way)."""
    return LoadedDataset(
        spec=spec,
        transitions=tr,
        source=source,
        path=path,
        episode_returns=returns,
        rows=len(tr),
        raw_terminals=int(tr.terminals.sum()),
        raw_timeouts=int(np.asarray(tr.extras.get("timeouts", np.zeros(len(tr)))).sum()),
        episode_lengths=lengths,
        metadata=metadata,
        found_by=found_by,
        terminal_split_returns=returns,
    )


# Fitting an ensemble or a CVAE holds rows out: a cell needs one to train on and one to hold out.
MIN_TRANSITIONS = 2


def load_file(
    spec: DatasetSpec, path: str | os.PathLike, *, kind: str | None = None, found_by: str = "file"
) -> LoadedDataset:
    """Read one file (D4RL layout, or Minari ``main_data.hdf5``) as the dataset ``spec``; a file
    with fewer usable transitions than a cell needs is refused with the count.

    The last file read is kept (one entry, its arrays read-only): a command reads its dataset
    with every check before its flow starts, and the flow's import stage then takes the same
    rows instead of reading the file a second time. A file changed since is read again."""
    key = (spec.name, kind, found_by, file_identity(path))
    if _LAST_READ and _LAST_READ[0] == key:
        return _LAST_READ[1]
    loaded = _checked_read(spec, Path(path), kind, found_by)
    _LAST_READ[:] = [key, loaded]
    return loaded


#: the last (key, dataset) :func:`load_file` read
_LAST_READ: list[Any] = []


def _checked_read(spec: DatasetSpec, path: Path, kind: str | None, found_by: str) -> LoadedDataset:
    loaded = _read_file(spec, path, kind, found_by)
    _check_action_bound(spec, loaded)
    if len(loaded.transitions) < MIN_TRANSITIONS:
        raise DatasetFormatError(
            loaded.path,
            f"{len(loaded.transitions)} usable transitions from {loaded.rows} rows (timeout rows and "
            f"each episode's last row have no next observation); a cell needs at least {MIN_TRANSITIONS}",
        )
    for name in FIELDS:
        getattr(loaded.transitions, name).flags.writeable = False
    return loaded


# Slack for actions stored at the bound after a float32 round trip.
ACTION_BOUND_SLACK = 1e-5


def _check_action_bound(spec: DatasetSpec, loaded: LoadedDataset) -> None:
    """Refuse actions outside the env's action space: the learners' actors and the rollout
    policies squash into it, so such rows would be imitated by nothing and score nothing."""
    actions = loaded.transitions.actions
    outside = np.abs(actions) > spec.max_action * (1 + ACTION_BOUND_SLACK)
    if outside.any():
        rows = np.unique(np.nonzero(outside)[0])
        raise DatasetFormatError(
            loaded.path,
            f"{len(rows)} rows hold actions outside {spec.name}'s action space [-{spec.max_action:g}, "
            f"{spec.max_action:g}] (range seen {float(actions.min()):.4g} to {float(actions.max()):.4g}; "
            f"first rows: {rows[:5].tolist()})",
        )


def _read_file(spec: DatasetSpec, path: Path, kind: str | None, found_by: str) -> LoadedDataset:
    path = Path(path)
    if kind is None:
        kind = "minari" if path.name == "main_data.hdf5" else "hdf5"
    if kind == "minari":
        tr, returns = read_minari_transitions(path, obs_dim=spec.obs_dim, act_dim=spec.act_dim)
        return _loaded_transitions(
            spec,
            tr,
            returns,
            np.bincount(tr.extras["episode"]),
            source="minari",
            path=path,
            metadata=read_minari_metadata(path),
            found_by=found_by,
        )
    raw = read_d4rl_file(path, obs_dim=spec.obs_dim, act_dim=spec.act_dim, load_infos=False)
    if not raw.has_timeouts:  # D4RL's fallback: a step counter against the env's limit
        raw = replace(raw, timeouts=implied_timeouts(raw.terminals, spec.horizon))
    tr = qlearning_transitions(raw)
    return LoadedDataset(
        spec=spec,
        transitions=tr,
        source="rebuilt" if _is_rebuilt(raw.metadata) else "d4rl-file",
        path=path,
        episode_returns=raw.episode_returns(),
        rows=len(raw),
        raw_terminals=int(raw.terminals.sum()),
        raw_timeouts=int(raw.timeouts.sum()),
        episode_lengths=raw.episode_lengths(),
        metadata=raw.metadata,
        found_by=found_by,
        terminal_split_returns=raw.episode_returns(split_on_timeouts=False),
    )


def load_dataset(
    name: str,
    *,
    dataset_dir: str | os.PathLike | None = None,
    file: str | os.PathLike | None = None,
    download: bool | None = None,
    progress: bool = True,
    seed: int = 0,
) -> LoadedDataset:
    """Find and read a dataset by name (see :mod:`cabi_core.datasets.locate` for the search).

    ``download``: None follows ``$CABI_DOWNLOAD`` (on unless '0'); ``seed`` only matters for
    generated sets (``riskworld-random``). Raises :class:`DatasetNotFoundError` (what was tried,
    what to do) or :class:`DatasetFormatError` (which file, what is wrong).
    """
    spec = get_spec(name)
    if spec.domain == "toy" and file is None:
        return _load_generated(spec, seed)
    hit = locate(spec, file=file, dataset_dir=dataset_dir, download=download, progress=progress)
    return load_file(spec, hit.path, kind=hit.kind, found_by=hit.how)


def _stats(x: np.ndarray | list[float]) -> dict[str, float | None]:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"mean": None, "std": None, "min": None, "max": None}
    return {
        "mean": float(x.mean()),
        "std": float(x.std()),
        "min": float(x.min()),
        "max": float(x.max()),
    }


def describe(ds: LoadedDataset) -> dict[str, Any]:
    """The JSON-able summary printed by ``python -m cabi_core.datasets info``."""
    tr = ds.transitions
    ret = _stats(ds.episode_returns)
    norm = _stats(ds.spec.normalized_score(ds.episode_returns)) if len(ds.episode_returns) else _stats([])
    meta = {k: v for k, v in ds.metadata.items() if isinstance(v, (str, int, float, bool, type(None)))}
    return {
        "id": ds.spec.d4rl_id or ds.spec.name,
        "name": ds.spec.name,
        "path": str(ds.path) if ds.path is not None else None,
        "source": ds.source,
        "found_by": ds.found_by,
        "env_id": ds.spec.env_id,
        "rows": ds.rows,
        "transitions": len(tr),
        "terminals": int(tr.terminals.sum()),
        "timeouts": ds.raw_timeouts,
        "raw_terminals": ds.raw_terminals,
        "obs_dim": tr.obs_dim,
        "act_dim": tr.act_dim,
        "episodes": len(ds.episode_returns),
        "episode_length": _stats(ds.episode_lengths),
        "return": ret,
        "normalized_return": norm,
        "reward": _stats(tr.rewards),
        "episodes_split_at_terminals_only": len(ds.terminal_split_returns),
        "return_split_at_terminals_only": _stats(ds.terminal_split_returns),
        "metadata": meta,
    }
