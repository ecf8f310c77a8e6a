"""MuJoCo locomotion evaluation envs: gymnasium's ``-v4`` versions of D4RL's envs.

``Hopper-v4``, ``HalfCheetah-v4`` and ``Walker2d-v4`` keep the model files and reward rules of the
``-v3`` envs D4RL used (``-v5`` changes Walker2d's foot friction and the healthy reward), with the
same dims, frame skip and dt, and D4RL's 1000-step limit.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np

MUJOCO_ENV_IDS = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}
MUJOCO_HORIZON = 1000


def make_mujoco_env(task: str, *, max_episode_steps: int | None = None, **kwargs) -> gym.Env:
    if task not in MUJOCO_ENV_IDS:
        raise ValueError(f"unknown MuJoCo task {task!r}; valid: {list(MUJOCO_ENV_IDS)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium flags -v4 as superseded by -v5; we want v4
        return gym.make(MUJOCO_ENV_IDS[task], max_episode_steps=max_episode_steps or MUJOCO_HORIZON, **kwargs)


def true_step_fn(task: str):
    """The simulator as a batched one-step function ``(obs, actions) → (next_obs, rewards, done)``.

    Locomotion observations hold every position but the root x (which no dynamics depend on) and
    every velocity, so the state can be set from an observation: qpos = [0, obs[:nq−1]],
    qvel = obs[nq−1:]. Hopper and Walker2d clip velocities to ±10 in the observation; a clipped
    row is set from the clipped values (the error of such rows is an upper bound).
    """
    env = make_mujoco_env(task)
    sim: Any = env.unwrapped  # the MuJoCo env: model, set_state
    nq = sim.model.nq

    def step(observations, actions):
        next_obs, rewards, done = [], [], []
        for obs, act in zip(np.asarray(observations, np.float64), np.asarray(actions, np.float64), strict=False):
            sim.set_state(np.concatenate([[0.0], obs[: nq - 1]]), obs[nq - 1 :])
            o, r, terminated, _, _ = sim.step(act)
            next_obs.append(o)
            rewards.append(r)
            done.append(terminated)
        return np.asarray(next_obs, np.float32), np.asarray(rewards, np.float32), np.asarray(done)

    return step
