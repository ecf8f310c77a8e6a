"""Evaluation environments: ``make_env(name_or_task)`` gives the env a dataset is scored on.

* MuJoCo: ``Hopper-v4``, ``HalfCheetah-v4``, ``Walker2d-v4`` (1000 steps);
* Adroit: ``AdroitHand*-v1`` with D4RL's reward recomputed from the simulator state and pen's
  end-on-drop rule, horizons pen 100 / door, hammer, relocate 200 (:mod:`cabi_core.envs.adroit`);
* RiskWorld: :class:`cabi_core.envs.riskworld.RiskWorldEnv` (imported lazily).
"""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np

from cabi_core.envs.adroit import ADROIT_ENV_IDS, make_adroit_env
from cabi_core.envs.mujoco import MUJOCO_ENV_IDS, make_mujoco_env
from cabi_core.envs.riskworld import RiskWorldEnv

__all__ = ["TASKS", "make_env", "resolve_task", "sim_state"]

TASKS = (*MUJOCO_ENV_IDS, *ADROIT_ENV_IDS, "riskworld")
_ENV_ID_TO_TASK = {v.lower(): k for k, v in {**MUJOCO_ENV_IDS, **ADROIT_ENV_IDS}.items()}


def resolve_task(name_or_task: str) -> str:
    """'hopper', 'hopper-medium', 'hopper-medium-v0', 'Hopper-v4', 'riskworld-random' → task.

    A dataset is named ``<task>-<kind>`` (D4RL's ids add ``-v0``), so its task is read off the
    name; which kinds exist is the dataset registry's business, and the registry, not this
    module, refuses an unknown dataset."""
    key = str(name_or_task).strip().lower()
    if key in _ENV_ID_TO_TASK:
        return _ENV_ID_TO_TASK[key]
    key = re.sub(r"-v\d+$", "", key.replace("_", "-"))
    for task in sorted(TASKS, key=len, reverse=True):
        if key == task or key.startswith(f"{task}-"):
            return task
    raise ValueError(
        f"unknown task or dataset {name_or_task!r}; tasks: {', '.join(TASKS)} "
        "(dataset names like 'hopper-medium' and D4RL ids are accepted too)"
    )


def make_env(name_or_task: str, seed: int | None = None, **kwargs) -> gym.Env:
    """The evaluation env of a task or dataset; with ``seed``, reset and action space are seeded.

    With a seed the env is reset once here (``env.reset(seed=seed)``), so later plain
    ``env.reset()`` calls continue that seeded stream.
    """
    task = resolve_task(name_or_task)
    if task in MUJOCO_ENV_IDS:
        env = make_mujoco_env(task, **kwargs)
    elif task in ADROIT_ENV_IDS:
        env = make_adroit_env(task, **kwargs)
    else:
        env = RiskWorldEnv(**kwargs)
    if seed is not None:
        env.reset(seed=int(seed))
        env.action_space.seed(int(seed))
    return env


def sim_state(env) -> dict[str, np.ndarray]:
    """The simulator state D4RL stores as ``infos/*``: Adroit's ``get_env_state()`` (qpos, qvel and
    the scene's targets), MuJoCo's qpos and qvel, nothing for envs without a simulator."""
    u = env.unwrapped
    if hasattr(u, "get_env_state"):
        return {k: np.asarray(v, dtype=np.float32).ravel() for k, v in u.get_env_state().items()}
    data = getattr(u, "data", None)
    if data is not None and hasattr(data, "qpos"):
        return {
            "qpos": np.asarray(data.qpos, dtype=np.float32).copy(),
            "qvel": np.asarray(data.qvel, dtype=np.float32).copy(),
        }
    return {}
