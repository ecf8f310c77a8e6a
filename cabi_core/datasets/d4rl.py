"""Reader for D4RL's HDF5 files, with ``d4rl.qlearning_dataset``'s exact semantics.

A D4RL file holds one row per environment step, episodes concatenated in time order:
``observations`` (N, obs), ``actions`` (N, act), ``rewards`` (N,) or (N, 1), ``terminals`` (N,)
or (N, 1), usually ``timeouts`` (N,), optionally ``next_observations``, ``infos/*`` and
``metadata/*``. :func:`read_d4rl_file` reads and validates such a file into a :class:`RawDataset`;
:func:`qlearning_transitions` turns the rows into transitions exactly as D4RL did:

* for i in 0 … N−2 (the last row is always dropped): s = obs[i], s' = obs[i+1] (a stored
  ``next_observations`` is ignored), done = terminals[i];
* rows with ``timeouts[i]`` true are dropped.

Episode boundaries (split at terminals or timeouts, as ``d4rl.sequence_dataset``) stay available:
each transition carries extras ``episode`` (episode index), ``row`` (row in the file) and
``timeouts`` (true on the last kept transition of an episode that ended by a time limit).

Only h5py is used to read (no pickle anywhere).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cabi_core.datasets.errors import DatasetFormatError
from cabi_core.transitions import RowDims, Transitions

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
FLAG_KEYS = ("terminals", "timeouts")


@dataclass
class RawDataset(RowDims):
    """The validated rows of one D4RL-layout file (float32 arrays, bool flags)."""

    path: str
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    has_timeouts: bool = True
    infos: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    extra_keys: list[str] = field(default_factory=list)

    def episode_ids(self) -> np.ndarray:
        """Episode index of every row; an episode ends at a terminal or timeout row."""
        ends = self.terminals | self.timeouts
        ids = np.zeros(len(self), dtype=np.int64)
        if len(self) > 1:
            ids[1:] = np.cumsum(ends[:-1])
        return ids

    def episode_returns(self, split_on_timeouts: bool = True) -> np.ndarray:
        """Sum of rewards per episode over all rows (D4RL ``sequence_dataset`` episodes).

        With ``split_on_timeouts=False`` episodes end only at terminals (e.g. the 25 Adroit
        human demos, whose mid-demo timeouts are an artefact of the 200-step limit).
        """
        if len(self) == 0:
            return np.zeros(0)
        ends = self.terminals | self.timeouts if split_on_timeouts else self.terminals.copy()
        ids = np.zeros(len(self), dtype=np.int64)
        ids[1:] = np.cumsum(ends[:-1])
        return np.bincount(ids, weights=self.rewards.astype(np.float64))

    def episode_lengths(self, split_on_timeouts: bool = True) -> np.ndarray:
        ends = self.terminals | self.timeouts if split_on_timeouts else self.terminals.copy()
        ids = np.zeros(len(self), dtype=np.int64)
        if len(self) > 1:
            ids[1:] = np.cumsum(ends[:-1])
        return np.bincount(ids)


def _fmt_shape(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _read_flags(path: str, key: str, arr: np.ndarray, n: int) -> np.ndarray:
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DatasetFormatError(path, f"'{key}' has shape {_fmt_shape(arr.shape)}, expected ({n},)")
    if arr.dtype == np.bool_:
        return arr
    if not np.issubdtype(arr.dtype, np.number):
        raise DatasetFormatError(path, f"'{key}' has dtype {arr.dtype}, expected bool or 0/1 numbers")
    finite = np.isfinite(arr)
    if not finite.all():
        raise DatasetFormatError(path, f"'{key}' holds {int((~finite).sum())} NaN/inf values")
    bad = ~np.isin(arr, (0, 1))
    if bad.any():
        i = int(np.argmax(bad))
        raise DatasetFormatError(path, f"'{key}' must hold only 0/1 (or bool); row {i} holds {arr[i]!r}")
    return arr.astype(bool)


def _check_finite(path: str, key: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        rows = np.unique(np.nonzero(bad)[0])
        raise DatasetFormatError(
            path,
            f"'{key}' holds {int(bad.sum())} NaN/inf values (first rows: {rows[:5].tolist()})",
        )


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO" and value.ndim == 0:
            return _decode(value[()])
        if value.ndim == 0:
            return value.item()
        if value.size <= 64:
            return [_decode(v) for v in value.tolist()]
        return f"<array {value.dtype} {_fmt_shape(value.shape)}>"
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """Only the ``metadata/*`` entries (and file attrs) of a D4RL-layout file."""
    path = str(path)
    try:
        with h5py.File(path, "r") as h5:
            out = {k: _decode(v) for k, v in h5.attrs.items()}
            grp = h5.get("metadata")
            if grp is not None:
                keys: list[str] = []
                grp.visititems(lambda n, o: keys.append(n) if isinstance(o, h5py.Dataset) else None)
                out.update({k: _decode(grp[k][()]) for k in keys})
            return out
    except OSError as exc:
        raise DatasetFormatError(path, f"cannot read the HDF5 file: {exc}") from exc


def read_d4rl_file(
    path: str | os.PathLike,
    *,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    load_infos: bool = True,
) -> RawDataset:
    """Read and validate one D4RL-layout HDF5 file.

    Raises :class:`DatasetFormatError` naming the file and the problem for: a file that is not
    HDF5 or is truncated, missing keys, dims that differ from ``obs_dim``/``act_dim``, mismatched
    row counts, NaN/inf values and flags that are not bool/0-1.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "no such file")
    size = os.path.getsize(path)
    if size == 0:
        raise DatasetFormatError(path, "file is empty (0 bytes): an interrupted download?")
    if not h5py.is_hdf5(path):
        with open(path, "rb") as fh:
            head = fh.read(16)
        hint = ""
        if head.lstrip().startswith((b"<", b"{")):
            hint = " (it looks like an HTML/JSON page: a failed download?)"
        raise DatasetFormatError(path, f"not an HDF5 file ({size} bytes, starts {head[:8]!r}){hint}")
    try:
        with h5py.File(path, "r") as h5:
            keys: list[str] = []
            h5.visititems(lambda name, obj: keys.append(name) if isinstance(obj, h5py.Dataset) else None)
            missing = [k for k in REQUIRED_KEYS if k not in keys]
            if missing:
                raise DatasetFormatError(
                    path,
                    f"missing required keys {missing}; the file holds {sorted(keys)[:20]}. "
                    "A D4RL file needs observations, actions, rewards and terminals.",
                )
            data = {k: h5[k][()] for k in (*REQUIRED_KEYS, "timeouts") if k in keys}
            infos = {}
            if load_infos:
                infos = {k[len("infos/") :]: h5[k][()] for k in keys if k.startswith("infos/")}
            metadata: dict[str, Any] = {}
            for k in keys:
                if k.startswith("metadata/"):
                    metadata[k[len("metadata/") :]] = _decode(h5[k][()])
            for k, v in h5.attrs.items():
                metadata.setdefault(k, _decode(v))
            extra = [k for k in keys if k not in data and not k.startswith(("infos/", "metadata/"))]
    except DatasetFormatError:
        raise
    except (OSError, KeyError, RuntimeError, ValueError) as exc:
        raise DatasetFormatError(
            path, f"cannot read the HDF5 file ({size} bytes; truncated or corrupt?): {exc}"
        ) from exc

    obs = np.asarray(data["observations"])
    act = np.asarray(data["actions"])
    n = len(obs)
    if obs.ndim != 2:
        raise DatasetFormatError(path, f"'observations' has shape {_fmt_shape(obs.shape)}, expected (N, obs_dim)")
    if act.ndim != 2:
        raise DatasetFormatError(path, f"'actions' has shape {_fmt_shape(act.shape)}, expected (N, act_dim)")
    rew = np.asarray(data["rewards"])
    if rew.ndim == 2 and rew.shape[1] == 1:
        rew = rew[:, 0]
    if rew.ndim != 1:
        raise DatasetFormatError(path, f"'rewards' has shape {_fmt_shape(rew.shape)}, expected ({n},)")
    lengths = {"observations": n, "actions": len(act), "rewards": len(rew), "terminals": len(data["terminals"])}
    if "timeouts" in data:
        lengths["timeouts"] = len(data["timeouts"])
    if len(set(lengths.values())) != 1:
        raise DatasetFormatError(path, f"arrays have different row counts: {lengths}")
    if n < 2:
        raise DatasetFormatError(path, f"holds {n} rows; at least 2 are needed for one transition")
    if obs_dim is not None and obs.shape[1] != obs_dim:
        raise DatasetFormatError(
            path, f"observations have {obs.shape[1]} dims, the task expects {obs_dim} (wrong file for this dataset?)"
        )
    if act_dim is not None and act.shape[1] != act_dim:
        raise DatasetFormatError(
            path, f"actions have {act.shape[1]} dims, the task expects {act_dim} (wrong file for this dataset?)"
        )
    for key, arr in (("observations", obs), ("actions", act), ("rewards", rew)):
        if not np.issubdtype(arr.dtype, np.number):
            raise DatasetFormatError(path, f"'{key}' has non-numeric dtype {arr.dtype}")
        _check_finite(path, key, arr)
    terminals = _read_flags(path, "terminals", np.asarray(data["terminals"]), n)
    has_timeouts = "timeouts" in data
    timeouts = (
        _read_flags(path, "timeouts", np.asarray(data["timeouts"]), n) if has_timeouts else np.zeros(n, dtype=bool)
    )
    for k, v in infos.items():
        if len(v) != n:
            raise DatasetFormatError(path, f"'infos/{k}' has {len(v)} rows, expected {n}")
    return RawDataset(
        path=path,
        observations=obs.astype(np.float32, copy=False),
        actions=act.astype(np.float32, copy=False),
        rewards=rew.astype(np.float32, copy=False),
        terminals=terminals,
        timeouts=timeouts,
        has_timeouts=has_timeouts,
        infos=infos,
        metadata=metadata,
        extra_keys=extra,
    )


def implied_timeouts(terminals: np.ndarray, max_episode_steps: int) -> np.ndarray:
    """D4RL's fallback for files without ``timeouts``: a step counter, transcribed literally.

    ``qlearning_dataset`` then treats row i as a final timestep when its counter equals
    ``max_episode_steps − 1``; the counter resets there and at terminals (after a terminal it
    restarts at 1, a quirk of D4RL's loop that is kept for exact equality).
    """
    n = len(terminals)
    out = np.zeros(n, dtype=bool)
    episode_step = 0
    for i in range(n - 1):
        if episode_step == max_episode_steps - 1:
            out[i] = True
            episode_step = 0
            continue
        if terminals[i]:
            episode_step = 0
        episode_step += 1
    return out


def qlearning_transitions(raw: RawDataset, max_episode_steps: int | None = None) -> Transitions:
    """``d4rl.qlearning_dataset`` on the rows (see the module docstring), plus extras.

    For a file without ``timeouts``, pass the env's ``max_episode_steps`` to reproduce D4RL's
    step-counter fallback (:func:`implied_timeouts`); without it no row is dropped but the last.
    """
    if not raw.has_timeouts and max_episode_steps:
        raw = replace(raw, timeouts=implied_timeouts(raw.terminals, max_episode_steps), has_timeouts=False)
    n = len(raw)
    idx = np.arange(n - 1)
    keep = ~raw.timeouts[:-1]
    rows = idx[keep]
    episode = raw.episode_ids()
    # A kept transition i is the last of a time-limited episode when row i+1 is a timeout row.
    truncated_next = raw.timeouts[1:] & ~raw.terminals[:-1]
    return Transitions(
        observations=raw.observations[rows],
        actions=raw.actions[rows],
        rewards=raw.rewards[rows],
        next_observations=raw.observations[rows + 1],
        terminals=raw.terminals[rows].astype(np.float32),
        extras={
            "timeouts": truncated_next[rows],
            "episode": episode[rows],
            "row": rows.astype(np.int64),
        },
    )


def write_d4rl_file(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping[str, Any] | None = None,
    *,
    compression: str | None = "gzip",
) -> Path:
    """Write rows in D4RL layout (keys as given, e.g. ``infos/qpos``), atomically.

    ``metadata`` values become scalar datasets under ``metadata/`` (as D4RL does); dicts and
    lists are stored as JSON strings.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as h5:
        for key, arr in arrays.items():
            arr = np.asarray(arr)
            h5.create_dataset(key, data=arr, compression=compression if arr.ndim else None)
        for key, value in (metadata or {}).items():
            if isinstance(value, (dict, list, tuple)):
                value = json.dumps(value, sort_keys=True)
            if value is None:
                value = "null"
            h5.create_dataset(f"metadata/{key}", data=value)
    os.replace(tmp, path)
    return path
