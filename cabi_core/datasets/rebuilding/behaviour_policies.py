"""Loader (and writer) for ``mlp-policy/1`` files: small Gaussian MLP policies in a neutral .npz.

Format: array ``meta`` holds a JSON string (format, task, env_id,
activation relu|tanh, squash tanh|clip, obs_clip, log_std_range, source, measured); float32
arrays ``obs_shift``, ``obs_scale``, hidden layers ``W0, b0, W1, b1, …`` (W is out × in),
``W_mean, b_mean``, optional ``out_scale``/``out_shift`` on the mean, and either ``log_std``
(state-independent) or a head ``W_log_std, b_log_std`` clamped to ``log_std_range``.

Actions: ``tanh``: a = tanh(mean + std·ε); ``clip``: a = clip(mean + std·ε, −1, 1); the mean action
squashes the mean the same way. Read with ``np.load(allow_pickle=False)`` only.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "mlp-policy/1"


class PolicyFormatError(ValueError):
    """The file is not a valid mlp-policy/1 file; the message names it and what is wrong."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)


_ACTS: dict[str, Callable[[np.ndarray], np.ndarray]] = {"relu": lambda x: np.maximum(x, 0.0), "tanh": np.tanh}


@dataclass
class MLPPolicy:
    """A numpy Gaussian MLP policy; works on one observation (obs_dim,) or a batch (B, obs_dim)."""

    hidden: list[tuple[np.ndarray, np.ndarray]]
    w_mean: np.ndarray
    b_mean: np.ndarray
    obs_shift: np.ndarray
    obs_scale: np.ndarray
    activation: str = "relu"
    squash: str = "tanh"
    obs_clip: float | None = None
    log_std: np.ndarray | None = None
    w_log_std: np.ndarray | None = None
    b_log_std: np.ndarray | None = None
    log_std_range: tuple[float, float] = (-20.0, 2.0)
    out_scale: np.ndarray | None = None
    out_shift: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    path: str | None = None

    @property
    def obs_dim(self) -> int:
        return int(self.obs_shift.shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.b_mean.shape[0])

    @property
    def task(self) -> str | None:
        return self.meta.get("task")

    @property
    def env_id(self) -> str | None:
        return self.meta.get("env_id")

    @property
    def source(self) -> str:
        return str(self.meta.get("source", ""))

    def _features(self, obs: np.ndarray) -> np.ndarray:
        x = (np.asarray(obs, dtype=np.float64) - self.obs_shift) / self.obs_scale
        if self.obs_clip is not None:
            x = np.clip(x, -self.obs_clip, self.obs_clip)
        act = _ACTS[self.activation]
        for w, b in self.hidden:
            x = act(x @ w.T + b)
        return x

    def mean_and_log_std(self, obs) -> tuple[np.ndarray, np.ndarray]:
        h = self._features(obs)
        mean = h @ self.w_mean.T + self.b_mean
        if self.out_scale is not None:
            mean = mean * self.out_scale
        if self.out_shift is not None:
            mean = mean + self.out_shift
        if self.w_log_std is not None:
            log_std = h @ self.w_log_std.T + self.b_log_std
            log_std = np.clip(log_std, *self.log_std_range)
        else:
            if self.log_std is None:
                raise ValueError("the policy has neither a log-std head nor a fixed log_std")
            log_std = np.broadcast_to(self.log_std, mean.shape)
        return mean, log_std

    def _squash(self, x: np.ndarray) -> np.ndarray:
        return np.tanh(x) if self.squash == "tanh" else np.clip(x, -1.0, 1.0)

    def mean_action(self, obs) -> np.ndarray:
        mean, _ = self.mean_and_log_std(obs)
        return self._squash(mean).astype(np.float32)

    def sample(self, obs, rng: np.random.Generator) -> np.ndarray:
        mean, log_std = self.mean_and_log_std(obs)
        eps = rng.standard_normal(mean.shape)
        return self._squash(mean + np.exp(log_std) * eps).astype(np.float32)

    def act(self, obs, *, deterministic: bool = False, rng: np.random.Generator | None = None) -> np.ndarray:
        if deterministic:
            return self.mean_action(obs)
        return self.sample(obs, rng if rng is not None else np.random.default_rng())

    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {"obs_shift": self.obs_shift, "obs_scale": self.obs_scale}
        for i, (w, b) in enumerate(self.hidden):
            out[f"W{i}"], out[f"b{i}"] = w, b
        out["W_mean"], out["b_mean"] = self.w_mean, self.b_mean
        optional = {
            "out_scale": self.out_scale,
            "out_shift": self.out_shift,
            "log_std": self.log_std,
            "W_log_std": self.w_log_std,
            "b_log_std": self.b_log_std,
        }
        out.update({key: val for key, val in optional.items() if val is not None})
        return {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}


def _get(z, key, path) -> np.ndarray:
    if key not in z:
        raise PolicyFormatError(path, f"missing array {key!r} (arrays: {sorted(z)})")
    return np.asarray(z[key], dtype=np.float64)


def load_policy(path: str | os.PathLike) -> MLPPolicy:
    """Read an ``mlp-policy/1`` .npz (no pickle) and check its shapes."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as npz:
            z = {k: npz[k] for k in npz.files}
    except ValueError as exc:
        raise PolicyFormatError(path, f"not a pickle-free .npz: {exc}") from exc
    except Exception as exc:  # zipfile.BadZipFile, OSError
        raise PolicyFormatError(path, f"cannot read as .npz: {exc}") from exc
    if "meta" not in z:
        raise PolicyFormatError(path, "no 'meta' array (is this an mlp-policy/1 file?)")
    try:
        meta = json.loads(str(z["meta"]))
    except ValueError as exc:
        raise PolicyFormatError(path, f"'meta' is not JSON: {exc}") from exc
    if meta.get("format") != FORMAT:
        raise PolicyFormatError(path, f"format is {meta.get('format')!r}, expected {FORMAT!r}")
    activation = meta.get("activation", "relu")
    squash = meta.get("squash", "tanh")
    if activation not in _ACTS:
        raise PolicyFormatError(path, f"unknown activation {activation!r}")
    if squash not in ("tanh", "clip"):
        raise PolicyFormatError(path, f"unknown squash {squash!r}")
    layers = sorted(int(m.group(1)) for k in z if (m := re.fullmatch(r"W(\d+)", k)))
    if layers != list(range(len(layers))):
        raise PolicyFormatError(path, f"hidden layers must be W0..W{{n-1}}, found {layers}")
    hidden = [(_get(z, f"W{i}", path), _get(z, f"b{i}", path)) for i in layers]
    obs_shift, obs_scale = _get(z, "obs_shift", path), _get(z, "obs_scale", path)
    prev = obs_shift.shape[0]
    for i, (w, b) in enumerate(hidden):
        if w.shape[1] != prev or b.shape != (w.shape[0],):
            raise PolicyFormatError(path, f"layer {i}: W{w.shape} / b{b.shape} do not chain from width {prev}")
        prev = w.shape[0]
    w_mean, b_mean = _get(z, "W_mean", path), _get(z, "b_mean", path)
    if w_mean.shape[1] != prev or b_mean.shape != (w_mean.shape[0],):
        raise PolicyFormatError(path, f"W_mean{w_mean.shape} does not fit width {prev}")
    has_head = "W_log_std" in z
    if not has_head and "log_std" not in z:
        raise PolicyFormatError(path, "needs 'log_std' or 'W_log_std'/'b_log_std'")
    rng = meta.get("log_std_range") or (-20.0, 2.0)
    return MLPPolicy(
        hidden=hidden,
        w_mean=w_mean,
        b_mean=b_mean,
        obs_shift=obs_shift,
        obs_scale=obs_scale,
        activation=activation,
        squash=squash,
        obs_clip=meta.get("obs_clip"),
        log_std=None if has_head else _get(z, "log_std", path),
        w_log_std=_get(z, "W_log_std", path) if has_head else None,
        b_log_std=_get(z, "b_log_std", path) if has_head else None,
        log_std_range=(float(rng[0]), float(rng[1])),
        out_scale=_get(z, "out_scale", path) if "out_scale" in z else None,
        out_shift=_get(z, "out_shift", path) if "out_shift" in z else None,
        meta=meta,
        path=str(path),
    )


def save_policy(path: str | os.PathLike, policy: MLPPolicy, meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``policy`` as an ``mlp-policy/1`` .npz (atomic rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = {**policy.meta, **(meta or {})}
    m.update(
        format=FORMAT,
        activation=policy.activation,
        squash=policy.squash,
        obs_clip=policy.obs_clip,
    )
    if policy.w_log_std is not None:
        m["log_std_range"] = list(policy.log_std_range)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(m)), **policy.to_arrays())  # type: ignore[arg-type]  # numpy's stub lets **kwds fill allow_pickle
    os.replace(tmp, path)
    return path


def evaluate_policy(
    policy: MLPPolicy,
    env,
    episodes: int = 10,
    *,
    deterministic: bool = False,
    seed: int = 0,
) -> np.ndarray:
    """Undiscounted returns of ``episodes`` episodes in ``env`` (a gymnasium env)."""
    rng = np.random.default_rng(seed)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        total, done = 0.0, False
        while not done:
            a = policy.act(obs, deterministic=deterministic, rng=rng)
            obs, r, term, trunc, _ = env.step(a)
            total += float(r)
            done = term or trunc
        returns.append(total)
    return np.array(returns)
