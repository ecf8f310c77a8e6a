"""medium-replay: D4RL's recipe — train SAC from scratch and keep its replay buffer.

D4RL's v0 medium-replay sets are the replay buffer of the SAC run that produced the "medium"
policy, up to the point where training was stopped (≈ 100k env steps for halfcheetah/walker2d,
≈ 200k for hopper). Here: a compact SAC (twin Q, tanh-Gaussian actor, learned temperature) on the
gymnasium env; every environment step becomes one row in time order (D4RL layout, terminals =
env termination, timeouts = time limit). Training stops at ``total_steps`` or, with
``target_score``, at the first evaluation whose D4RL-normalised score reaches it.

The final actor is also returned as an ``mlp-policy/1`` policy (a "medium" policy for the
``medium`` recipe), written with ``policy_out``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from cabi_core.datasets.rebuilding.behaviour_policies import save_policy
from cabi_core.datasets.rebuilding.sac import SAC
from cabi_core.datasets.registry import DatasetSpec

# D4RL v0 medium-replay buffer sizes in env steps (its files hold 100,899 / 200,918 / 100,929 transitions).
DEFAULT_STEPS = {"hopper": 200_000, "halfcheetah": 100_000, "walker2d": 100_000}


def _evaluate(agent: SAC, spec: DatasetSpec, episodes: int, seed: int) -> float:
    # why: gymnasium and MuJoCo only when a recipe runs; `flows.rebuild`'s start does without them
    from cabi_core.envs import make_env

    env = make_env(spec.task)
    total = 0.0
    for ep in range(episodes):
        obs, _ = env.reset(seed=10_000 + seed + ep)
        done = False
        while not done:
            obs, r, term, trunc, _ = env.step(agent.act(obs, deterministic=True))
            total += float(r)
            done = term or trunc
    env.close()
    return total / episodes


def rebuild_medium_replay(
    spec: DatasetSpec,
    *,
    seed: int = 0,
    total_steps: int | None = None,
    target_score: float | None = None,
    start_steps: int = 5000,
    batch_size: int = 256,
    update_every: int = 1,
    eval_every: int = 10_000,
    eval_episodes: int = 5,
    hidden: int = 256,
    progress: bool = False,
    policy_out: str | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Train SAC on ``spec``'s env; return its replay buffer as D4RL rows and metadata.

    The first ``start_steps`` actions are uniform random; gradient updates (``update_every``
    per ``update_every`` env steps) begin once ``batch_size`` rows exist.
    """
    # why: gymnasium and MuJoCo only when a recipe runs; `flows.rebuild`'s start does without them
    from cabi_core.envs import make_env, sim_state

    if spec.domain != "mujoco":
        raise ValueError(f"medium-replay exists only for the MuJoCo tasks, not {spec.name}")
    total_steps = int(total_steps or DEFAULT_STEPS[spec.task])
    env = make_env(spec.task)
    obs_dim, act_dim = spec.obs_dim, spec.act_dim
    agent = SAC(obs_dim, act_dim, hidden=hidden, seed=seed)
    rng = np.random.default_rng(seed)
    rows: dict[str, Any] = {
        "observations": np.zeros((total_steps, obs_dim), np.float32),
        "actions": np.zeros((total_steps, act_dim), np.float32),
        "rewards": np.zeros(total_steps, np.float32),
        "terminals": np.zeros(total_steps, bool),
        "timeouts": np.zeros(total_steps, bool),
        "next_observations": np.zeros((total_steps, obs_dim), np.float32),
        "infos/qpos": None,
        "infos/qvel": None,
    }  # the infos columns are allocated at the first step, once the state's size is known
    obs, _ = env.reset(seed=seed)
    evals: list[tuple[int, float]] = []
    eval_returns: list[tuple[int, float]] = []
    n = 0
    t0 = time.time()
    bar = tqdm(total=total_steps, desc=f"SAC {spec.task}", disable=not progress, mininterval=5.0)
    for n in range(1, total_steps + 1):
        i = n - 1
        st = sim_state(env)
        for k in ("qpos", "qvel"):
            if rows[f"infos/{k}"] is None:
                rows[f"infos/{k}"] = np.zeros((total_steps, st[k].size), np.float32)
            rows[f"infos/{k}"][i] = st[k]
        a = rng.uniform(-1, 1, act_dim).astype(np.float32) if n <= start_steps else agent.act(obs)
        nobs, r, term, trunc, _ = env.step(a)
        rows["observations"][i], rows["actions"][i], rows["rewards"][i] = obs, a, r
        rows["next_observations"][i] = nobs
        rows["terminals"][i] = bool(term)
        rows["timeouts"][i] = bool(trunc) and not bool(term)
        obs = nobs
        if term or trunc:
            obs, _ = env.reset()
        if n >= min(start_steps, batch_size) and n % update_every == 0:
            for _ in range(update_every):
                idx = rng.integers(0, n, batch_size)
                agent.update(
                    {
                        "obs": rows["observations"][idx],
                        "act": rows["actions"][idx],
                        "rew": rows["rewards"][idx],
                        "obs2": rows["next_observations"][idx],
                        "done": rows["terminals"][idx].astype(np.float32),
                    }
                )
        if n % eval_every == 0 or n == total_steps:
            ret = _evaluate(agent, spec, eval_episodes, seed)
            score = float(spec.normalized_score(ret))
            evals.append((n, score))
            eval_returns.append((n, ret))
            if progress:
                bar.set_postfix(score=f"{score:.1f}")
                bar.write(
                    f"SAC {spec.task}: step {n}, evaluated return {ret:.1f} (normalised {score:.1f}), "
                    f"{time.time() - t0:.0f} s"
                )
            if target_score is not None and score >= target_score:
                break
        if progress and n % 1000 == 0:
            bar.update(1000)
    bar.close()
    env.close()
    out = {k: v[:n] for k, v in rows.items() if k != "next_observations" and v is not None}
    policy = agent.to_policy({"task": spec.task, "env_id": spec.env_id})
    if policy_out:
        save_policy(policy_out, policy)
    meta = {
        "cabi_recipe": "medium-replay",
        "policy_source": "SAC replay buffer (cabi)",
        "sac_env_steps": int(n),
        "sac_start_steps": start_steps,
        "sac_target_score": target_score,
        "sac_evaluations": [[int(s), round(v, 2)] for s, v in evals],  # [env step, normalised score]
        "sac_evaluation_returns": [[int(s), round(v, 1)] for s, v in eval_returns],  # [env step, raw return]
        "sac_seconds": round(time.time() - t0, 1),
    }
    return out, meta
