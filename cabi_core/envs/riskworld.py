"""RiskWorld, the 2-D toy task of CABI's appendix A, as a gymnasium environment.

The appendix fixes: state (x, y) in D = [-1.5, 1.5]^2; start uniform in D1, the quarter disc of
radius 1 around the corner (-1.5, -1.5); actions in [-0.5, 0.5]^2 that move the agent by the
action; reward -3 and episode end inside the danger disc D2 (radius 0.5 at the origin), +1 inside
the goal disc D3 (radius 0.8 around (1.5, 1.5), intersected with D), else 0; the agent may not
leave D; 300 steps per episode.

Where the appendix is silent we take the natural reading, each a setting of ``RiskWorldConfig``:
- ``boundary="clip"``: a move that would leave D ends on D's edge (the position is clipped
  coordinate-wise), rather than being refused (``"stay"``: the agent keeps its position).
- ``reward_on="next"``: the reward and the end are judged on the state reached, s' (the agent is
  rewarded for *being* in a region), rather than on the state acted from (``"current"``).
- "Inside" a disc means strictly closer than its radius.

The dynamics are also exposed as batched numpy functions (``true_step``) so imagined transitions
can be scored against the real simulator.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

BOUND = 1.5
MAX_ACTION = 0.5
START_CORNER = np.array([-1.5, -1.5])
START_RADIUS = 1.0
DANGER_CENTER = np.array([0.0, 0.0])
DANGER_RADIUS = 0.5
GOAL_CENTER = np.array([1.5, 1.5])
GOAL_RADIUS = 0.8
DANGER_REWARD = -3.0
GOAL_REWARD = 1.0


class RiskWorldConfig(BaseModel):
    """The appendix's rules, with our readings of its silences as visible settings."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    max_steps: int = Field(300, ge=1, description="episode length (appendix A: 300)")
    boundary: Literal["clip", "stay"] = "clip"
    reward_on: Literal["next", "current"] = "next"


def in_danger(states: np.ndarray) -> np.ndarray:
    """Inside D2: the disc of radius 0.5 at the origin (open disc)."""
    return np.linalg.norm(np.asarray(states)[..., :2] - DANGER_CENTER, axis=-1) < DANGER_RADIUS


def in_goal(states: np.ndarray) -> np.ndarray:
    """Inside D3: the disc of radius 0.8 around (1.5, 1.5), intersected with D."""
    states = np.asarray(states)
    return (np.linalg.norm(states[..., :2] - GOAL_CENTER, axis=-1) < GOAL_RADIUS) & inside_domain(states)


def inside_domain(states: np.ndarray) -> np.ndarray:
    """Inside D = [-1.5, 1.5]^2 (closed: the edge belongs to D)."""
    return np.all(np.abs(np.asarray(states)[..., :2]) <= BOUND, axis=-1)


def true_step(
    states: np.ndarray, actions: np.ndarray, config: RiskWorldConfig | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RiskWorld's real one-step dynamics on a batch: (next_states, rewards, dones).

    Actions outside the box are clipped to it, as the environment does.
    """
    config = config or RiskWorldConfig()
    states = np.asarray(states, dtype=np.float64)
    actions = np.clip(np.asarray(actions, dtype=np.float64), -MAX_ACTION, MAX_ACTION)
    moved = states + actions
    if config.boundary == "clip":
        next_states = np.clip(moved, -BOUND, BOUND)
    else:
        next_states = np.where(inside_domain(moved)[..., None], moved, states)
    judged = next_states if config.reward_on == "next" else states
    danger = in_danger(judged)
    rewards = np.where(danger, DANGER_REWARD, np.where(in_goal(judged), GOAL_REWARD, 0.0))
    return next_states.astype(np.float32), rewards.astype(np.float32), danger


def sample_start(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniform over D1, the quarter disc of radius 1 at (-1.5, -1.5) towards the centre."""
    size = 1 if n is None else n
    radius = START_RADIUS * np.sqrt(rng.uniform(0.0, 1.0, size))  # sqrt: uniform in area
    angle = rng.uniform(0.0, np.pi / 2, size)
    points = START_CORNER + np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=-1)
    points = points.astype(np.float32)
    return points[0] if n is None else points


class RiskWorldEnv(gym.Env):
    """Gymnasium env: observation (x, y), action (dx, dy) in [-0.5, 0.5]^2."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium declares metadata an instance attribute

    def __init__(self, config: RiskWorldConfig | None = None) -> None:
        self.config = config or RiskWorldConfig()
        self.observation_space = gym.spaces.Box(-BOUND, BOUND, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-MAX_ACTION, MAX_ACTION, shape=(2,), dtype=np.float32)
        self._state = np.zeros(2, dtype=np.float32)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "state" in options:
            self._state = np.asarray(options["state"], dtype=np.float32)
        else:
            self._state = sample_start(self.np_random)
        self._steps = 0
        return self._state.copy(), {}

    def step(self, action):
        next_state, reward, done = true_step(self._state[None], np.asarray(action)[None], self.config)
        self._state = next_state[0]
        self._steps += 1
        terminated = bool(done[0])
        truncated = not terminated and self._steps >= self.config.max_steps
        return self._state.copy(), float(reward[0]), terminated, truncated, {}


def scripted_policy(states: np.ndarray) -> np.ndarray:
    """A near-optimal hand-written policy: skirt D2 on the side, then sit in D3.

    Used only to define RiskWorld's reference return for a normalised score.
    """
    states = np.atleast_2d(states).astype(np.float64)
    # Go to a waypoint beside D2 first, then to the goal's centre, at full speed.
    waypoint = np.array([0.55, -0.55])
    before = (states[:, 0] < waypoint[0] - 1e-6) & (states[:, 1] < 0.0)
    target = np.where(before[:, None], waypoint, GOAL_CENTER - 0.3)
    return np.clip(target - states, -MAX_ACTION, MAX_ACTION).astype(np.float32)


def _mean_return(policy, episodes: int, seed: int) -> float:
    env = RiskWorldEnv()
    rng = np.random.default_rng(seed)
    total = 0.0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            action = policy(obs[None], rng)[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
    return total / episodes


def reference_returns(episodes: int = 200, seed: int = 0) -> tuple[float, float]:
    """(uniform-random return, scripted near-optimal return): how the constants below were made."""
    random_ret = _mean_return(lambda s, rng: rng.uniform(-MAX_ACTION, MAX_ACTION, (len(s), 2)), episodes, seed)
    expert_ret = _mean_return(lambda s, rng: scripted_policy(s), episodes, seed)
    return random_ret, expert_ret


# Normalised-score constants in D4RL's sense (0 = uniform random policy, 100 = the scripted
# policy above), measured with ``reference_returns(200, 0)``; a test re-measures them.
RISKWORLD_REF_MIN = -1.75
RISKWORLD_REF_MAX = 294.275
