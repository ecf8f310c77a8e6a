"""Small synthetic systems with known answers, shared by the core tests."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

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
