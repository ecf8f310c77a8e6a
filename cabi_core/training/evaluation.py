"""Seeded evaluation episodes of a deterministic policy on a gymnasium environment.

``evaluate`` runs E episodes, at most ``parallel`` of them in lock-step (one batched policy call
per step for all running episodes), each on its own environment reset with its own seed. The
episode seeds depend only on (seed, episode index), and the policy runs inside a forked torch RNG
seeded from ``seed``, so an evaluation neither depends on nor disturbs the training RNG streams:
the same weights and seed give the same returns, and a resumed run evaluates like an
uninterrupted one.

The D4RL-normalised score is computed by a passed-in ``normalizer`` (returns → scores), e.g.
``lambda r: registry.normalized_score(name, r)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

Policy = Callable[[np.ndarray], np.ndarray]  # (B, obs_dim) → (B, act_dim)
EnvFactory = Callable[[], Any]  # → a gymnasium.Env with a time limit
Normalizer = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EvaluationResult:
    returns: np.ndarray  # (E,) undiscounted episode returns
    lengths: np.ndarray  # (E,) episode lengths in steps
    normalized: np.ndarray | None  # (E,) normalised scores, when a normaliser was given

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def score(self) -> float:
        """Mean normalised score (the mean return when no normaliser was given)."""
        return float(np.mean(self.normalized)) if self.normalized is not None else self.mean_return

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean_return": self.mean_return,
            "std_return": float(np.std(self.returns)),
            "score": self.score,
            "returns": [float(x) for x in self.returns],
            "lengths": [int(x) for x in self.lengths],
            "normalized": None if self.normalized is None else [float(x) for x in self.normalized],
        }


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """Independent, reproducible reset seeds for episodes 0 … E−1 of an evaluation."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(episodes, dtype=np.uint32)]


def evaluate(
    policy: Policy,
    env_factory: EnvFactory,
    *,
    episodes: int,
    seed: int,
    normalizer: Normalizer | None = None,
    parallel: int = 10,
    max_steps: int | None = None,
) -> EvaluationResult:
    """Run ``episodes`` seeded episodes of ``policy``; ``max_steps`` is a safety cap on top of
    the environment's own time limit."""
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    seeds = episode_seeds(seed, episodes)
    returns = np.zeros(episodes, dtype=np.float64)
    lengths = np.zeros(episodes, dtype=np.int64)
    envs = [env_factory() for _ in range(min(parallel, episodes))]
    try:
        with torch.random.fork_rng(devices=_gpus_in_use(), device_type="cuda"):
            torch.manual_seed(seed)
            for start in range(0, episodes, len(envs)):
                ids = list(range(start, min(start + len(envs), episodes)))
                _run_wave(policy, envs, ids, seeds, returns, lengths, max_steps)
    finally:
        for env in envs:
            env.close()
    normalized = None if normalizer is None else np.asarray(normalizer(returns), dtype=np.float64)
    return EvaluationResult(returns, lengths, normalized)


def _gpus_in_use() -> list[int]:
    """The GPUs whose RNG an evaluation forks: all of them once this process has used CUDA (a
    policy on a GPU draws its noise there), none before (forking them would start CUDA)."""
    return list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []


def _run_wave(policy, envs, ids, seeds, returns, lengths, max_steps) -> None:
    obs = {i: np.asarray(envs[k].reset(seed=seeds[i])[0], dtype=np.float32) for k, i in enumerate(ids)}
    env_of = {i: envs[k] for k, i in enumerate(ids)}
    running = list(ids)
    while running:
        actions = np.asarray(policy(np.stack([obs[i] for i in running])))
        still = []
        for i, action in zip(running, actions, strict=False):
            o, r, terminated, truncated, _ = env_of[i].step(action)
            returns[i] += float(r)
            lengths[i] += 1
            obs[i] = np.asarray(o, dtype=np.float32)
            capped = max_steps is not None and lengths[i] >= max_steps
            if not (terminated or truncated or capped):
                still.append(i)
        running = still
