"""Builders of small synthetic files in D4RL's exact layouts (for the dataset tests)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np


def write_h5(path: Path, arrays: dict, compression="gzip") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as h5:
        for k, v in arrays.items():
            v = np.asarray(v)
            h5.create_dataset(k, data=v, compression=compression if v.ndim else None)
    return path


def mujoco_v0_arrays(obs_dim=11, act_dim=3, seed=0, column_flags=False, float_flags=False):
    """Three hopper-like episodes: 4 steps ending terminal, 5 ending timeout, 3 cut (no flag).

    Rows: 12. qlearning_dataset: rows 0..10 are candidates, row 8 (the timeout) is dropped →
    10 transitions, 1 terminal (row 3).
    """
    rng = np.random.default_rng(seed)
    n = 12
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[3] = True
    timeouts[8] = True
    obs = rng.standard_normal((n, obs_dim)).astype(np.float32)
    arrays = {
        "observations": obs,
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": np.arange(n, dtype=np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
        # D4RL's v0 files carry no next_observations; a stored one must be ignored anyway
        "next_observations": np.full((n, obs_dim), 99.0, np.float32),
    }
    if float_flags:
        arrays["terminals"] = terminals.astype(np.float32)
        arrays["timeouts"] = timeouts.astype(np.float32)
    if column_flags:
        arrays["rewards"] = arrays["rewards"][:, None]
        arrays["terminals"] = arrays["terminals"][:, None]
    return arrays


def adroit_human_arrays(obs_dim=39, act_dim=28, lengths=(7, 6), timeout_step=4, seed=0):
    """Adroit human layout: demos of the given lengths, a timeout at ``timeout_step`` inside
    each demo, terminal at each demo's last step, infos/qpos and infos/qvel.

    With (7, 6) and step 4: rows 13; timeouts at rows 4 and 11; terminals at 6 and 12.
    qlearning: candidates 0..11, drop rows 4 and 11 → 10 transitions, 1 terminal (row 6;
    the terminal at row 12 is the dropped last row).
    """
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    start = 0
    for length in lengths:
        terminals[start + length - 1] = True
        timeouts[start + timeout_step] = True
        start += length
    return {
        "observations": rng.standard_normal((n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
        "infos/qpos": rng.standard_normal((n, 30)).astype(np.float32),
        "infos/qvel": rng.standard_normal((n, 30)).astype(np.float32),
    }


def write_minari(
    root: Path,
    task="door",
    kind="human",
    version=2,
    episodes=(5, 3),
    obs_dim=39,
    act_dim=28,
    truncate_last=True,
    seed=0,
) -> Path:
    rng = np.random.default_rng(seed)
    d = root / "D4RL" / task / f"{kind}-v{version}" / "data"
    d.mkdir(parents=True, exist_ok=True)
    with h5py.File(d / "main_data.hdf5", "w") as h5:
        for i, t in enumerate(episodes):
            g = h5.create_group(f"episode_{i}")
            g.create_dataset("observations", data=rng.standard_normal((t + 1, obs_dim)).astype(np.float32))
            g.create_dataset("actions", data=rng.uniform(-1, 1, (t, act_dim)).astype(np.float32))
            g.create_dataset("rewards", data=np.ones(t, np.float64))
            term = np.zeros(t, bool)
            trunc = np.zeros(t, bool)
            if truncate_last and i == len(episodes) - 1:
                trunc[-1] = True
            else:
                term[-1] = True
            g.create_dataset("terminations", data=term)
            g.create_dataset("truncations", data=trunc)
    (d / "metadata.json").write_text(f'{{"dataset_id": "D4RL/{task}/{kind}-v{version:d}"}}')
    return d / "main_data.hdf5"
