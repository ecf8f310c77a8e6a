"""Seeded evaluation on tiny gymnasium environments defined here."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from cabi_core.training.evaluation import episode_seeds, evaluate
from tests.helpers import Bandit

torch.set_num_threads(1)


class Walk(gym.Env):
    """Reward = action each step; terminates when the position passes 3, else a time limit."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(0, 1))
        return np.array([self.x], np.float32), {}

    def step(self, action):
        a = float(np.asarray(action)[0])
        self.x += a
        return np.array([self.x], np.float32), a, self.x > 3, False, {}


def optimal(obs):
    return 0.5 * obs[:, :1]


def walk_env():
    return gym.wrappers.TimeLimit(Walk(), max_episode_steps=10)


def test_optimal_policy_and_normaliser():
    res = evaluate(optimal, Bandit, episodes=7, seed=0, normalizer=lambda r: 100 * (r + 1), parallel=3)
    assert res.returns.shape == (7,) and np.allclose(res.returns, 0, atol=1e-6)
    assert res.score == pytest.approx(100.0) and res.lengths.tolist() == [1] * 7
    rand = evaluate(lambda o: np.zeros((len(o), 1)) - 1, Bandit, episodes=7, seed=0)
    assert rand.mean_return < -0.2 and rand.normalized is None and rand.score == rand.mean_return
    d = res.to_dict()
    assert d["score"] == pytest.approx(100.0) and len(d["returns"]) == 7


def test_seeded_reproducible_and_independent_of_parallelism():
    zero = lambda o: np.zeros((len(o), 1))  # noqa: E731
    a = evaluate(zero, Bandit, episodes=12, seed=5, parallel=5)
    b = evaluate(zero, Bandit, episodes=12, seed=5, parallel=12)
    c = evaluate(zero, Bandit, episodes=12, seed=6, parallel=5)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert not np.array_equal(a.returns, c.returns)
    assert len(set(a.returns.tolist())) == 12  # every episode has its own seed
    assert len(set(episode_seeds(5, 100))) == 100


def test_episode_lengths_termination_and_time_limit():
    forward = evaluate(lambda o: np.ones((len(o), 1)), walk_env, episodes=4, seed=0, parallel=2)
    assert forward.lengths.tolist() == [3] * 4  # x0 ∈ [0, 1), passes 3 after three steps
    assert np.all(forward.returns == forward.lengths)
    still = evaluate(lambda o: np.zeros((len(o), 1)), walk_env, episodes=3, seed=0)
    assert still.lengths.tolist() == [10, 10, 10]
    capped = evaluate(lambda o: np.zeros((len(o), 1)), walk_env, episodes=2, seed=0, max_steps=4)
    assert capped.lengths.tolist() == [4, 4]


def test_stochastic_policy_seeded_and_training_rng_untouched():
    def noisy(obs):
        return torch.randn(len(obs), 1).clamp(-1, 1).numpy()

    torch.manual_seed(0)
    expected_next = torch.rand(3)
    torch.manual_seed(0)
    r1 = evaluate(noisy, Bandit, episodes=5, seed=1)
    assert torch.equal(torch.rand(3), expected_next)  # the global stream was not consumed
    r2 = evaluate(noisy, Bandit, episodes=5, seed=1)
    np.testing.assert_array_equal(r1.returns, r2.returns)


def test_learner_act_batches_and_single():
    from cabi_core.agents import make_learner

    agent = make_learner("td3_bc", 2, 1, {"hidden_dim": 16}, seed=0)
    res = evaluate(agent.act, Bandit, episodes=4, seed=0)
    assert np.all(res.returns <= 0)
    assert agent.act(np.zeros(2, np.float32)).shape == (1,)
