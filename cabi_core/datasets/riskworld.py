"""RiskWorld-random: 10^4 steps of a uniform random policy (CABI appendix A)."""

from __future__ import annotations

import numpy as np

from cabi_core.envs.riskworld import MAX_ACTION, RiskWorldConfig, RiskWorldEnv
from cabi_core.transitions import Transitions


def collect_random_dataset(steps: int = 10_000, seed: int = 0, config: RiskWorldConfig | None = None) -> Transitions:
    """Roll a uniform random policy for ``steps`` environment steps, resetting at episode ends.

    Extras: ``timeouts`` (1 where the 300-step limit cut the episode) and ``episode`` (an id per
    episode), so episode returns can be recomputed.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    env = RiskWorldEnv(config)
    rng = np.random.default_rng(seed)
    assert env.observation_space.shape is not None  # a Box
    obs_dim = env.observation_space.shape[0]
    cols: dict[str, np.ndarray] = {
        "observations": np.empty((steps, obs_dim), np.float32),
        "actions": rng.uniform(-MAX_ACTION, MAX_ACTION, (steps, 2)).astype(np.float32),
        "rewards": np.empty(steps, np.float32),
        "next_observations": np.empty((steps, obs_dim), np.float32),
        "terminals": np.empty(steps, np.float32),
        "timeouts": np.zeros(steps, np.float32),
        "episode": np.empty(steps, np.int64),
    }
    obs, _ = env.reset(seed=seed)
    episode = 0
    for t in range(steps):
        next_obs, reward, terminated, truncated, _ = env.step(cols["actions"][t])
        cols["observations"][t] = obs
        cols["next_observations"][t] = next_obs
        cols["rewards"][t] = reward
        cols["terminals"][t] = float(terminated)
        cols["timeouts"][t] = float(truncated)
        cols["episode"][t] = episode
        obs = next_obs
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset()
    return Transitions.from_arrays(cols)
