"""Adroit evaluation envs (gymnasium-robotics ``AdroitHand*-v1``) with D4RL's rewards and rules.

Two differences from D4RL are undone here:

1. gymnasium-robotics 1.4.2 *adds* 0.1·‖palm − target‖ in door, hammer and relocate where D4RL
   subtracts it. :func:`d4rl_reward` recomputes D4RL's reward from the simulator state after each
   step (all four tasks, pen included, so one code path defines the reward).
2. D4RL's pen ends an episode when the pen drops (object z < 0.075); gymnasium's never ends.
   REF_MAX was measured with that rule, so :class:`D4RLAdroitWrapper` applies it.

Horizons: pen 100, door/hammer/relocate 200 (D4RL's -v0/-v1 limits).

:func:`replay_demos` replays a D4RL human file's actions from its recorded states
(``infos/qpos``, ``infos/qvel``) to check the reward recomputation against the file.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

ADROIT_TASKS = ("pen", "door", "hammer", "relocate")
ADROIT_ENV_IDS = {
    "pen": "AdroitHandPen-v1",
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "relocate": "AdroitHandRelocate-v1",
}
ADROIT_HORIZONS = {"pen": 100, "door": 200, "hammer": 200, "relocate": 200}
PEN_DROP_Z = 0.075

_registered = False


def _drop_reward_notice() -> None:
    """Remove gymnasium-robotics' "reward functions were updated" notice before its import.

    The package prints it on import, and inside a Prefect run with ``log_prints`` a print to
    stderr becomes a log line, so every Adroit cell's log carried it (redirecting stderr does not
    help: Prefect forwards whatever ``sys.stderr`` is). It is harmless here: it warns that the
    door, hammer and relocate envs' reward changed without a version bump, and no score here
    depends on that reward. :class:`D4RLAdroitWrapper` replaces it by D4RL's, recomputed from the
    simulator state (:func:`d4rl_reward`; gymnasium's stays in ``info['env_reward']`` for
    comparison only), and training reads the dataset's rewards. Other notices are kept.
    """
    try:
        # why: an optional package; absent, there is no notice to drop
        from farama_notifications import notifications
    except ImportError:
        return
    versions = notifications.get("gymnasium_robotics", {})
    for version, message in list(versions.items()):
        if "reward functions were updated" in message:
            del versions[version]


def register_adroit() -> None:
    """Register gymnasium-robotics' envs (once), silencing its import-time chatter."""
    global _registered
    if _registered:
        return
    _drop_reward_notice()
    with (
        warnings.catch_warnings(),
        contextlib.redirect_stdout(io.StringIO()),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        warnings.simplefilter("ignore")
        # why: gymnasium-robotics (MuJoCo's Adroit envs) only when an Adroit env is made, with its import-time chatter silenced
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    _registered = True


def _norm(x) -> float:
    return float(np.linalg.norm(x))


def door_reward(u) -> float:
    data = u.data
    handle = data.site_xpos[u.handle_site_id].ravel()
    palm = data.site_xpos[u.grasp_site_id].ravel()
    hinge = float(data.qpos[u.door_hinge_addrs])
    r = -0.1 * _norm(palm - handle)
    r += -0.1 * (hinge - 1.57) ** 2
    r += -1e-5 * float(np.sum(data.qvel**2))
    if hinge > 0.2:
        r += 2.0
    if hinge > 1.0:
        r += 8.0
    if hinge > 1.35:
        r += 10.0
    return r


def hammer_reward(u) -> float:
    data = u.data
    obj = data.xpos[u.obj_body_id].ravel()
    palm = data.site_xpos[u.S_grasp_site_id].ravel()
    tool = data.site_xpos[u.tool_site_id].ravel()
    nail = data.site_xpos[u.target_obj_site_id].ravel()
    goal = data.site_xpos[u.goal_site_id].ravel()
    dist = _norm(nail - goal)
    r = -0.1 * _norm(palm - obj)
    r -= _norm(tool - nail)
    r -= 10.0 * dist
    r -= 1e-2 * _norm(data.qvel.ravel())
    if obj[2] > 0.04 and tool[2] > 0.04:
        r += 2.0
    if dist < 0.020:
        r += 25.0
    if dist < 0.010:
        r += 75.0
    return r


def relocate_reward(u) -> float:
    data = u.data
    obj = data.xpos[u.obj_body_id].ravel()
    palm = data.site_xpos[u.S_grasp_site_id].ravel()
    target = data.site_xpos[u.target_obj_site_id].ravel()
    r = -0.1 * _norm(palm - obj)
    if obj[2] > 0.04:
        r += 1.0
        r += -0.5 * _norm(palm - target)
        r += -0.5 * _norm(obj - target)
    d = _norm(obj - target)
    if d < 0.1:
        r += 10.0
    if d < 0.05:
        r += 20.0
    return r


def pen_reward(u) -> float:
    data = u.data
    obj = data.xpos[u.obj_body_id].ravel()
    desired = data.site_xpos[u.eps_ball_site_id].ravel()
    obj_orien = (data.site_xpos[u.obj_t_site_id] - data.site_xpos[u.obj_b_site_id]) / u.pen_length
    tar_orien = (data.site_xpos[u.tar_t_site_id] - data.site_xpos[u.tar_b_site_id]) / u.tar_length
    dist = _norm(obj - desired)
    sim = float(np.dot(obj_orien, tar_orien))
    r = -dist + sim
    if dist < 0.075 and sim > 0.9:
        r += 10.0
    if dist < 0.075 and sim > 0.95:
        r += 50.0
    if obj[2] < PEN_DROP_Z:
        r -= 5.0
    return r


REWARD_FNS = {
    "door": door_reward,
    "hammer": hammer_reward,
    "relocate": relocate_reward,
    "pen": pen_reward,
}


def d4rl_reward(task: str, env) -> float:
    """D4RL's reward for the current simulator state of an Adroit env (wrapped or not)."""
    return REWARD_FNS[task](env.unwrapped)


def pen_dropped(env) -> bool:
    u = env.unwrapped
    return bool(u.data.xpos[u.obj_body_id].ravel()[2] < PEN_DROP_Z)


class D4RLAdroitWrapper(gym.Wrapper):
    """Replace the reward by D4RL's; for pen, end the episode when the pen drops.

    ``info['env_reward']`` keeps gymnasium's own reward for comparison.
    """

    def __init__(self, env: gym.Env, task: str):
        super().__init__(env)
        if task not in REWARD_FNS:
            raise ValueError(f"unknown Adroit task {task!r}; valid: {sorted(REWARD_FNS)}")
        self.task = task

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["env_reward"] = float(reward)
        reward = d4rl_reward(self.task, self.env)
        if self.task == "pen" and pen_dropped(self.env):
            terminated = True
            info["pen_dropped"] = True
        return obs, reward, terminated, truncated, info


def make_adroit_env(task: str, *, max_episode_steps: int | None = None, **kwargs) -> gym.Env:
    """``AdroitHand<Task>-v1`` with D4RL reward, pen's end-on-drop and D4RL's horizon."""
    if task not in ADROIT_ENV_IDS:
        raise ValueError(f"unknown Adroit task {task!r}; valid: {list(ADROIT_ENV_IDS)}")
    register_adroit()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(
            ADROIT_ENV_IDS[task],
            max_episode_steps=max_episode_steps or ADROIT_HORIZONS[task],
            **kwargs,
        )
    return D4RLAdroitWrapper(env, task)


# ---- replaying recorded demos -------------------------------------------------------------


def _set_door_body_from_obs(u, qpos, qvel, obs) -> None:
    """Door's frame position is randomised at reset and not in qpos: infer it from the obs.

    The observation holds the handle site position (obs[32:35]); the frame body only
    translates the door, so one correction step makes the handle match.
    """
    u.set_state(qpos, qvel)
    handle = u.data.site_xpos[u.handle_site_id].ravel().copy()
    u.model.body_pos[u.door_body_id] = u.model.body_pos[u.door_body_id] + (obs[32:35] - handle)
    u.set_state(qpos, qvel)


def set_recorded_state(task: str, env, qpos, qvel, obs=None, extra: dict | None = None) -> None:
    """Put the simulator in a recorded state.

    ``extra`` holds the rest of the env's ``get_env_state()`` dict (e.g. door_body_pos,
    desired_orien, board_pos, target_pos), as rebuilt files record under ``infos/``; with it any
    task can be restored. Without it, door's frame is inferred from the recorded obs (D4RL's
    human files store only qpos/qvel) and the other tasks cannot be restored.
    """
    u = env.unwrapped
    qpos = np.asarray(qpos, dtype=np.float64)
    qvel = np.asarray(qvel, dtype=np.float64)
    if extra:
        state = {k: np.asarray(v, dtype=np.float64) for k, v in extra.items()}
        state.update(qpos=qpos, qvel=qvel)
        u.set_env_state(state)
        return
    if task == "door":
        if obs is None:
            raise ValueError("door needs the recorded observation to place the door frame")
        _set_door_body_from_obs(u, qpos, qvel, np.asarray(obs, dtype=np.float64))
    elif task in ("pen", "hammer", "relocate"):
        # Targets/boards of these tasks live in the model, not in qpos; their replay would need
        # the demo's init_state_dict. Only door is checked here (the one real file we have).
        raise NotImplementedError(
            f"replaying {task} demos needs the target/board positions, which D4RL's infos do not hold"
        )
    else:
        raise ValueError(f"unknown Adroit task {task!r}")


@dataclass
class ReplayResult:
    file_returns: np.ndarray  # per demo, from the file's rewards
    replay_returns: np.ndarray  # per demo, open loop from the demo's first recorded state
    onestep_returns: np.ndarray  # per demo, each step from its own recorded state
    onestep_max_abs_error: float  # max |reward − file reward| over all one-step replays
    lengths: np.ndarray


def replay_demos(raw, task: str, *, max_demos: int | None = None) -> ReplayResult:
    """Replay a D4RL Adroit human file (RawDataset with infos/qpos, infos/qvel).

    Demos end at ``terminals`` (the mid-demo timeouts are ignored: the env here is unwrapped,
    without a time limit). For each demo: (a) open loop — set its first recorded state and step
    all its actions; (b) one step — set every recorded state and step its action once.
    """
    if "qpos" not in raw.infos or "qvel" not in raw.infos:
        raise ValueError(f"{raw.path}: replay needs infos/qpos and infos/qvel")
    env = make_adroit_env(task)
    env.reset(seed=0)
    base = env.unwrapped
    ends = np.nonzero(raw.terminals)[0]
    starts = np.concatenate([[0], ends[:-1] + 1])
    if max_demos is not None:
        starts, ends = starts[:max_demos], ends[:max_demos]
    qpos, qvel = raw.infos["qpos"], raw.infos["qvel"]
    unwrapped: Any = base.unwrapped  # the Adroit env: get_env_state
    space = getattr(unwrapped, "_state_space", None)  # what set_env_state accepts
    wanted = set(space.spaces if space is not None else unwrapped.get_env_state()) - {"qpos", "qvel"}
    extra_keys = sorted(wanted) if wanted <= set(raw.infos) else []
    extra_at = lambda t: {k: raw.infos[k][t] for k in extra_keys}  # noqa: E731
    file_ret, rep_ret, one_ret, lengths = [], [], [], []
    max_err = 0.0
    for s, e in zip(starts, ends, strict=False):
        set_recorded_state(task, base, qpos[s], qvel[s], raw.observations[s], extra_at(s))
        total = 0.0
        for t in range(s, e + 1):
            base.step(raw.actions[t])
            total += d4rl_reward(task, base)
        rep_ret.append(total)
        one = 0.0
        for t in range(s, e + 1):
            set_recorded_state(task, base, qpos[t], qvel[t], raw.observations[t], extra_at(t))
            base.step(raw.actions[t])
            r = d4rl_reward(task, base)
            max_err = max(max_err, abs(r - float(raw.rewards[t])))
            one += r
        one_ret.append(one)
        file_ret.append(float(np.sum(raw.rewards[s : e + 1], dtype=np.float64)))
        lengths.append(e - s + 1)
    env.close()
    return ReplayResult(np.array(file_ret), np.array(rep_ret), np.array(one_ret), max_err, np.array(lengths))
