"""Reader for a local Minari dataset (``.../<name>-v<N>/data/main_data.hdf5``), via h5py only.

Minari stores one group ``episode_{i}`` per episode with ``observations`` (T+1 rows, the last one
the final observation), ``actions``, ``rewards``, ``terminations`` and ``truncations`` (T rows).
Because the final observation is stored, every step is a transition: s = obs[t], s' = obs[t+1],
done = terminations[t]. (D4RL's row layout loses that last transition of each episode; Minari
does not, so a Minari copy yields slightly more transitions than the D4RL file.)

The rows can also be flattened into D4RL layout (:func:`minari_to_raw`) for code that wants
:class:`~cabi_core.datasets.d4rl.RawDataset` (e.g. replay with ``infos``).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import h5py
import numpy as np

from cabi_core.datasets.d4rl import RawDataset, _check_finite
from cabi_core.datasets.errors import DatasetFormatError
from cabi_core.transitions import Transitions


def _episode_keys(h5) -> list[str]:
    keys = [k for k in h5 if re.fullmatch(r"episode_\d+", k)]
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def read_minari_metadata(path: str | os.PathLike) -> dict:
    meta = Path(path).parent / "metadata.json"
    if meta.is_file():
        try:
            return json.loads(meta.read_text())
        except ValueError as exc:
            raise DatasetFormatError(meta, f"metadata.json is not valid JSON: {exc}") from exc
    return {}


def _read_episodes(path: str, obs_dim: int | None, act_dim: int | None):
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "no such file")
    if not h5py.is_hdf5(path):
        raise DatasetFormatError(path, "not an HDF5 file (a Minari main_data.hdf5 was expected)")
    episodes = []
    try:
        with h5py.File(path, "r") as h5:
            keys = _episode_keys(h5)
            if not keys:
                raise DatasetFormatError(
                    path, f"no 'episode_<i>' groups found (top-level keys: {sorted(h5.keys())[:10]})"
                )
            for k in keys:
                g = h5[k]
                need = ("observations", "actions", "rewards", "terminations", "truncations")
                missing = [n for n in need if n not in g]
                if missing:
                    raise DatasetFormatError(path, f"group {k} lacks {missing}")
                if not isinstance(g["observations"], h5py.Dataset):
                    raise DatasetFormatError(path, f"{k}/observations is a group (dict observations are not supported)")
                ep = {n: g[n][()] for n in need}
                t = len(ep["actions"])
                if len(ep["observations"]) != t + 1:
                    raise DatasetFormatError(
                        path, f"{k}: {len(ep['observations'])} observations for {t} actions (expected T+1)"
                    )
                for n in ("rewards", "terminations", "truncations"):
                    ep[n] = np.asarray(ep[n]).reshape(-1)
                    if len(ep[n]) != t:
                        raise DatasetFormatError(path, f"{k}/{n} has {len(ep[n])} rows, expected {t}")
                episodes.append(ep)
    except DatasetFormatError:
        raise
    except (OSError, KeyError, RuntimeError, ValueError) as exc:
        raise DatasetFormatError(path, f"cannot read the Minari HDF5 file (truncated or corrupt?): {exc}") from exc
    o = episodes[0]["observations"]
    a = episodes[0]["actions"]
    if obs_dim is not None and o.shape[-1] != obs_dim:
        raise DatasetFormatError(path, f"observations have {o.shape[-1]} dims, the task expects {obs_dim}")
    if act_dim is not None and a.shape[-1] != act_dim:
        raise DatasetFormatError(path, f"actions have {a.shape[-1]} dims, the task expects {act_dim}")
    return episodes


def read_minari_transitions(
    path: str | os.PathLike, *, obs_dim: int | None = None, act_dim: int | None = None
) -> tuple[Transitions, np.ndarray]:
    """(transitions, per-episode returns) of a Minari ``main_data.hdf5``."""
    path = str(path)
    episodes = _read_episodes(path, obs_dim, act_dim)
    obs, nxt, act, rew, term, trunc, epi = [], [], [], [], [], [], []
    for i, ep in enumerate(episodes):
        o = np.asarray(ep["observations"], dtype=np.float32)
        obs.append(o[:-1])
        nxt.append(o[1:])
        act.append(np.asarray(ep["actions"], dtype=np.float32))
        rew.append(np.asarray(ep["rewards"], dtype=np.float32))
        term.append(np.asarray(ep["terminations"]).astype(bool))
        trunc.append(np.asarray(ep["truncations"]).astype(bool))
        epi.append(np.full(len(ep["actions"]), i, dtype=np.int64))
    tr = Transitions(
        observations=np.concatenate(obs),
        actions=np.concatenate(act),
        rewards=np.concatenate(rew),
        next_observations=np.concatenate(nxt),
        terminals=np.concatenate(term).astype(np.float32),
        extras={"timeouts": np.concatenate(trunc), "episode": np.concatenate(epi)},
    )
    for key in ("observations", "actions", "rewards", "next_observations"):
        _check_finite(path, key, getattr(tr, key))
    returns = np.array([float(np.sum(ep["rewards"], dtype=np.float64)) for ep in episodes])
    return tr, returns


def minari_to_raw(path: str | os.PathLike, *, obs_dim: int | None = None, act_dim: int | None = None) -> RawDataset:
    """Flatten episodes into D4RL rows (final observations dropped; flags on the last row)."""
    path = str(path)
    episodes = _read_episodes(path, obs_dim, act_dim)
    cat = lambda key, f=lambda x: x: np.concatenate([f(ep[key]) for ep in episodes])  # noqa: E731
    return RawDataset(
        path=path,
        observations=cat("observations", lambda x: np.asarray(x[:-1], dtype=np.float32)),
        actions=cat("actions", lambda x: np.asarray(x, dtype=np.float32)),
        rewards=cat("rewards", lambda x: np.asarray(x, dtype=np.float32)),
        terminals=cat("terminations", lambda x: np.asarray(x).astype(bool)),
        timeouts=cat("truncations", lambda x: np.asarray(x).astype(bool)),
        metadata=read_minari_metadata(path),
    )
