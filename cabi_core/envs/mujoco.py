"""MuJoCo locomotion evaluation envs: gymnasium's ``-v4`` versions of D4RL's envs.

``Hopper-v4``, ``HalfCheetah-v4`` and ``Walker2d-v4`` keep the model files and reward rules of the
``-v3`` envs D4RL used (``-v5`` changes Walker2d's foot friction and the healthy reward), with the
same dims, frame skip and dt, and D4RL's 1000-step limit.
"""

from __future__ import annotations

import warnings

import gymnasium as gym

MUJOCO_ENV_IDS = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}
MUJOCO_HORIZON = 1000


def make_mujoco_env(task: str, *, max_episode_steps: int | None = None, **kwargs) -> gym.Env:
    if task not in MUJOCO_ENV_IDS:
        raise ValueError(f"unknown MuJoCo task {task!r}; valid: {list(MUJOCO_ENV_IDS)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium flags -v4 as superseded by -v5; we want v4
        return gym.make(
            MUJOCO_ENV_IDS[task], max_episode_steps=max_episode_steps or MUJOCO_HORIZON, **kwargs
        )
