"""Small synthetic systems with known answers, and shared fixtures, for the core tests."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from cabi_core.pipeline import store
from cabi_core.transitions import Transitions

A = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [-0.1, 0.0, 0.95]])
B = np.array([[0.3, 0.0], [0.0, 0.3], [0.2, -0.2]])
W = np.array([1.0, -0.5, 0.25])


def linear_gaussian(n: int, noise: float = 0.05, seed: int = 0) -> Transitions:
    """s' = A s + B a + N(0, noise^2 I), r = w.s + 0.5 |a|^2 (noise-free): a known system."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 3))
    a = rng.uniform(-1, 1, (n, 2))
    nxt = s @ A.T + a @ B.T + noise * rng.standard_normal((n, 3))
    r = s @ W + 0.5 * (a**2).sum(-1)
    return Transitions(s, a, r, nxt, np.zeros(n))


def linear_step(s: np.ndarray, a: np.ndarray):
    """The noise-free mean of ``linear_gaussian``: (s', r, done)."""
    nxt = s @ A.T + a @ B.T
    r = s @ W + 0.5 * (a**2).sum(-1)
    return nxt.astype(np.float32), r.astype(np.float32), np.zeros(len(s), bool)


class Bandit(gym.Env):
    """One step: s ~ U[−1, 1]², reward −(a − 0.5 s₀)², then terminated."""

    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.s, {}

    def step(self, action):
        r = -float((np.asarray(action)[0] - 0.5 * self.s[0]) ** 2)
        return self.s, r, True, False, {}


@pytest.fixture
def committed(tmp_path):
    """A store with one committed group ``stage/slot`` (key k1): arrays, a sub-group; (path, token)."""
    root = store.open_root(tmp_path / "s.zarr")
    group = store.begin_group(root, "stage/slot")
    store.write_arrays(group, {"weights": np.arange(200_000, dtype=np.float32).reshape(1000, 200),
                               "bias": np.ones(7, np.float64)})
    store.write_arrays(group.require_group("episodes"), {"returns": np.linspace(0, 1, 11)})
    token = store.commit_stage(group, "k1", {"summary": {}})
    return tmp_path / "s.zarr", token

