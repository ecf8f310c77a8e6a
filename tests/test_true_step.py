"""The true one-step functions behind Table 8 reproduce the simulator's own transitions."""

from __future__ import annotations

import numpy as np
import pytest

from cabi_core.envs import make_env
from cabi_core.envs.mujoco import true_step_fn
from cabi_core.reporting.metrics import true_one_step_errors
from cabi_core.transitions import Transitions


@pytest.mark.parametrize("task", ["hopper", "halfcheetah", "walker2d"])
def test_setting_the_state_from_an_observation_reproduces_a_step(task):
    env = make_env(task, seed=0)
    obs, _ = env.reset(seed=0)
    rows = []
    rng = np.random.default_rng(0)
    for _ in range(40):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, reward, nxt))
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
    o, a, r, n = (np.asarray(x, np.float32) for x in zip(*rows, strict=False))
    buffer = Transitions(o, a, r, n, np.zeros(len(r), np.float32))
    state_err, reward_err = true_one_step_errors(buffer, true_step_fn(task))
    nq = env.unwrapped.model.nq
    exact = np.abs(o[:, nq - 1 :]).max(axis=1) < 9.99  # Hopper/Walker2d clip velocities at ±10 in obs
    assert exact.sum() >= 5
    assert state_err[exact].max() < 1e-3 and reward_err[exact].max() < 1e-3
    wrong = Transitions(o, a, r, n + 0.5, np.zeros(len(r), np.float32))
    assert true_one_step_errors(wrong, true_step_fn(task))[0].min() > 0.4  # a wrong s' is caught
