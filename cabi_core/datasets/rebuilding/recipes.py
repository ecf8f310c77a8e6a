"""Rebuilding D4RL datasets offline with D4RL's recipes on gymnasium envs.

Each recipe returns *rows* in D4RL layout (a dict: observations, actions, rewards, terminals,
timeouts, ``infos/*`` with the simulator state) plus metadata; :func:`write_rebuilt` writes them as
an HDF5 file the reader treats like any D4RL file (``source`` = 'rebuilt' thanks to the
``metadata/cabi_recipe`` key).

Recipes:

* ``random``: uniform-random actions, obeying env ends (1M steps).
* ``policy`` (expert, medium): stochastic actions of an ``mlp-policy/1`` policy (1M steps).
* ``medium-expert``: medium rows (cut at their last episode end) followed by expert rows.
* ``adroit-expert``: 5000 fixed-length episodes of the DAPG policy, stochastic actions, env ends
  ignored (D4RL v0); ``terminals`` true at the last step of each episode (a v0 quirk, kept).
* ``cloned``: a behaviour-cloning policy fitted to the human demos; its fixed-length rollouts
  mixed 50/50 with the human rows tiled to the same length.
* ``medium-replay`` (SAC's replay buffer) lives in :mod:`cabi_core.datasets.rebuilding.medium_replay`
  (the SAC learner in :mod:`cabi_core.datasets.rebuilding.sac`).

Human sets cannot be rebuilt: the teleoperated demos are needed (:func:`recipe_for` says so).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from cabi_core import __version__
from cabi_core.datasets.d4rl import read_d4rl_file, write_d4rl_file
from cabi_core.datasets.locate import rebuilt_dir, sha256_file
from cabi_core.datasets.rebuilding.behaviour_policies import MLPPolicy, load_policy, save_policy
from cabi_core.datasets.rebuilding.medium_replay import rebuild_medium_replay
from cabi_core.datasets.registry import DatasetSpec, get_spec

ROW_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
RECIPE_VERSION = "1"

Rows = dict[str, np.ndarray]


class RebuildError(ValueError):
    """A dataset cannot be rebuilt as asked (the message says what is needed)."""


def recipe_for(name: str) -> str:
    """The recipe name of a dataset; RebuildError for human sets (they need the demos)."""
    spec = get_spec(name)
    if spec.domain == "toy":
        return "generated"
    if spec.kind == "human":
        raise RebuildError(
            f"{spec.name} cannot be rebuilt: it is the teleoperated human demos replayed in the "
            f"simulator; get D4RL's {spec.file_name} ({spec.url})"
        )
    if spec.kind == "random":
        return "random"
    if spec.domain == "adroit":
        return {"expert": "adroit-expert", "cloned": "cloned"}[spec.kind]
    return {
        "random": "random",
        "medium": "policy",
        "expert": "policy",
        "medium-expert": "medium-expert",
        "medium-replay": "medium-replay",
    }[spec.kind]


def needed_inputs(name: str) -> list[tuple[str, str]]:
    """(input, what it names) of each file the dataset's recipe reads: ``policy``,
    ``expert_policy`` or ``human_file``; RebuildError for the human sets, which cannot be rebuilt."""
    spec = get_spec(name)
    return {
        "policy": [("policy", "an mlp-policy/1 .npz")],
        "adroit-expert": [("policy", "an mlp-policy/1 .npz")],
        "medium-expert": [("policy", "the medium mlp-policy/1 .npz"), ("expert_policy", "the expert one")],
        "cloned": [("human_file", f"{spec.task}-v0_demos_clipped.hdf5")],
    }.get(recipe_for(spec.name), [])


def default_steps(spec: DatasetSpec) -> int:
    """D4RL's sizes: 1M rows; Adroit pen expert/cloned 500k (5000 × 100)."""
    if spec.domain == "adroit" and spec.task == "pen":
        return 500_000
    return 1_000_000


# ---- collecting rows --------------------------------------------------------------------------


def collect_rows(
    env,
    act_fn: Callable[[np.ndarray], np.ndarray],
    steps: int,
    *,
    seed: int = 0,
    episode_steps: int | None = None,
    terminal_at_episode_end: bool = False,
    record_state: bool = True,
    progress: bool = False,
    desc: str = "collect",
) -> Rows:
    """Run ``act_fn`` in ``env`` for ``steps`` rows, D4RL layout.

    Normal mode: an episode ends when the env terminates or truncates; ``terminals`` = env
    termination, ``timeouts`` = truncation by the time limit. Fixed-length mode
    (``episode_steps``): env ends are ignored and each episode runs exactly ``episode_steps``
    steps (D4RL's Adroit v0 expert/cloned scripts); with ``terminal_at_episode_end`` its last
    row is flagged terminal (as those files are), otherwise timeout.
    """
    # why: gymnasium and MuJoCo only when a recipe runs; `flows.rebuild`'s start does without them
    from cabi_core.envs import sim_state

    obs_space, act_space = env.observation_space, env.action_space
    obs_dim = int(np.prod(obs_space.shape))
    act_dim = int(np.prod(act_space.shape))
    lo, hi = act_space.low.astype(np.float32), act_space.high.astype(np.float32)
    rows: Rows = {
        "observations": np.zeros((steps, obs_dim), np.float32),
        "actions": np.zeros((steps, act_dim), np.float32),
        "rewards": np.zeros(steps, np.float32),
        "terminals": np.zeros(steps, bool),
        "timeouts": np.zeros(steps, bool),
    }
    infos: dict[str, np.ndarray] = {}
    obs, _ = env.reset(seed=seed)
    t_ep = 0
    bar = tqdm(total=steps, desc=desc, disable=not progress, mininterval=2.0)
    for i in range(steps):
        if record_state:
            for k, v in sim_state(env).items():
                if k not in infos:
                    infos[k] = np.zeros((steps, v.size), np.float32)
                infos[k][i] = v
        a = np.clip(np.asarray(act_fn(obs), dtype=np.float32).reshape(act_dim), lo, hi)
        nobs, r, term, trunc, _ = env.step(a)
        t_ep += 1
        rows["observations"][i] = obs
        rows["actions"][i] = a
        rows["rewards"][i] = r
        if episode_steps is not None:
            end = t_ep >= episode_steps
            if end:
                rows["terminals" if terminal_at_episode_end else "timeouts"][i] = True
        else:
            rows["terminals"][i] = bool(term)
            rows["timeouts"][i] = bool(trunc) and not bool(term)
            end = bool(term or trunc)
        if end:
            obs, _ = env.reset()
            t_ep = 0
        else:
            obs = nobs
        if progress and i % 1000 == 999:
            bar.update(1000)
    bar.close()
    for k, v in infos.items():
        rows[f"infos/{k}"] = v
    return rows


def cut_at_last_episode_end(rows: Rows) -> Rows:
    ends = np.nonzero(rows["terminals"] | rows["timeouts"])[0]
    if len(ends) == 0:
        return rows
    n = int(ends[-1]) + 1
    return {k: v[:n] for k, v in rows.items()}


def concat_rows(parts: list[Rows]) -> Rows:
    keys = set(parts[0])
    for p in parts[1:]:
        keys &= set(p)
    return {k: np.concatenate([p[k] for p in parts]) for k in sorted(keys)}


def episode_returns(rows: Rows) -> np.ndarray:
    ends = rows["terminals"] | rows["timeouts"]
    ids = np.zeros(len(ends), dtype=np.int64)
    ids[1:] = np.cumsum(ends[:-1])
    returns = np.bincount(ids, weights=rows["rewards"].astype(np.float64))
    if not ends[-1]:
        returns = returns[:-1]  # the unfinished last episode
    return returns


# ---- recipes ----------------------------------------------------------------------------------


def _make_env(spec: DatasetSpec):
    # why: gymnasium and MuJoCo only when a recipe runs; `flows.rebuild`'s start does without them
    from cabi_core.envs import make_env

    return make_env(spec.task)


def rebuild_random(spec: DatasetSpec, steps: int, seed: int = 0, progress: bool = False) -> tuple[Rows, dict]:
    env = _make_env(spec)
    rng = np.random.default_rng(seed + 1)
    lo, hi = env.action_space.low, env.action_space.high
    # env ends are obeyed (Adroit: time limit; pen also ends when the pen drops)
    rows = collect_rows(env, lambda o: rng.uniform(lo, hi), steps, seed=seed, progress=progress, desc=spec.name)
    env.close()
    return rows, {"cabi_recipe": "random", "policy_source": "uniform random actions"}


def _policy_meta(policy, policy_path) -> dict:
    meta = {"policy_source": policy.source, "policy_file": os.path.basename(str(policy_path))}
    if policy_path and os.path.isfile(policy_path):
        meta["policy_sha256"] = sha256_file(policy_path)
    return meta


def _check_policy(spec: DatasetSpec, policy) -> None:
    if policy.obs_dim != spec.obs_dim or policy.act_dim != spec.act_dim:
        raise RebuildError(
            f"policy {policy.path} has dims obs {policy.obs_dim} / act {policy.act_dim}; "
            f"{spec.name} needs {spec.obs_dim} / {spec.act_dim}"
        )
    if policy.task and policy.task != spec.task:
        raise RebuildError(f"policy {policy.path} is for task {policy.task!r}, not {spec.task!r}")


def rebuild_from_policy(
    spec: DatasetSpec,
    policy_path: str | os.PathLike,
    steps: int,
    seed: int = 0,
    *,
    stochastic: bool = True,
    progress: bool = False,
) -> tuple[Rows, dict]:
    """expert / medium (MuJoCo: obey env ends) and Adroit expert (fixed-length episodes)."""
    policy = load_policy(policy_path)
    _check_policy(spec, policy)
    env = _make_env(spec)
    rng = np.random.default_rng(seed + 1)
    act = (lambda o: policy.sample(o, rng)) if stochastic else policy.mean_action
    if spec.domain == "adroit":
        rows = collect_rows(
            env,
            act,
            steps,
            seed=seed,
            episode_steps=spec.horizon,
            terminal_at_episode_end=True,
            progress=progress,
            desc=spec.name,
        )
        recipe = "adroit-expert"
    else:
        rows = collect_rows(env, act, steps, seed=seed, progress=progress, desc=spec.name)
        recipe = "policy"
    env.close()
    return rows, {"cabi_recipe": recipe, "stochastic": bool(stochastic), **_policy_meta(policy, policy_path)}


def rebuild_medium_expert(medium: Rows, expert: Rows) -> Rows:
    """D4RL: medium then expert, concatenated; medium cut at its last episode end."""
    return concat_rows([cut_at_last_episode_end(medium), cut_at_last_episode_end(expert)])


# ---- cloned (Adroit) --------------------------------------------------------------------------


def clone_policy(
    observations: np.ndarray,
    actions: np.ndarray,
    *,
    hidden: tuple[int, ...] = (256, 256),
    steps: int = 20_000,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    meta: dict | None = None,
):
    """Behaviour cloning (MSE on the mean, tanh MLP, inputs standardised) → MLPPolicy.

    The state-independent log std is set to the log of the per-dimension residual std, so the
    clone's stochastic rollouts are as noisy as its fit. (D4RL's cloned sets used a BC policy
    with added noise; its exact net and noise are not published.)
    """
    # why: torch only when a policy is cloned; `flows.rebuild`'s start does without it
    import torch

    torch.manual_seed(seed)
    obs = torch.as_tensor(observations, dtype=torch.float32)
    act = torch.as_tensor(actions, dtype=torch.float32)
    shift = obs.mean(0)
    scale = obs.std(0).clamp_min(1e-3)
    layers, prev = [], obs.shape[1]
    for h in hidden:
        layers += [torch.nn.Linear(prev, h), torch.nn.Tanh()]
        prev = h
    layers.append(torch.nn.Linear(prev, act.shape[1]))
    net = torch.nn.Sequential(*layers)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    x_all = (obs - shift) / scale
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(obs), (batch_size,), generator=gen)
        loss = ((net(x_all[idx]) - act[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        resid = (net(x_all) - act).std(0).clamp_min(1e-3)
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    f64 = lambda t: t.detach().double().numpy()  # noqa: E731
    return MLPPolicy(
        hidden=[(f64(m.weight), f64(m.bias)) for m in lin[:-1]],
        w_mean=f64(lin[-1].weight),
        b_mean=f64(lin[-1].bias),
        obs_shift=f64(shift),
        obs_scale=f64(scale),
        activation="tanh",
        squash="clip",
        log_std=np.log(f64(resid)),
        meta={"format": "mlp-policy/1", "source": "behaviour cloning on human demos (cabi)", **(meta or {})},
    )


def tile_rows(rows: Rows, n: int) -> Rows:
    """Repeat whole rows cyclically to n rows; the last row gets a timeout flag if unflagged."""
    idx = np.arange(n) % len(rows["observations"])
    out = {k: v[idx] for k, v in rows.items()}
    if not (out["terminals"][-1] or out["timeouts"][-1]):
        out["timeouts"] = out["timeouts"].copy()
        out["timeouts"][-1] = True
    return out


def rebuild_cloned(
    spec: DatasetSpec,
    human_file: str | os.PathLike,
    steps: int,
    seed: int = 0,
    *,
    bc_steps: int = 20_000,
    progress: bool = False,
    policy_out: str | os.PathLike | None = None,
) -> tuple[Rows, dict]:
    """BC on the human demos, fixed-length rollouts for steps/2 rows, + human rows tiled."""
    human = read_d4rl_file(human_file, obs_dim=spec.obs_dim, act_dim=spec.act_dim)
    policy = clone_policy(
        human.observations, human.actions, steps=bc_steps, seed=seed, meta={"task": spec.task, "env_id": spec.env_id}
    )
    if policy_out:
        save_policy(policy_out, policy)
    env = _make_env(spec)
    rng = np.random.default_rng(seed + 1)
    n_bc = steps // 2
    bc = collect_rows(
        env,
        lambda o: policy.sample(o, rng),
        n_bc,
        seed=seed,
        episode_steps=spec.horizon,
        terminal_at_episode_end=True,
        progress=progress,
        desc=f"{spec.name} (bc)",
    )
    env.close()
    human_rows = {k: getattr(human, k) for k in ROW_KEYS}
    tiled = tile_rows(human_rows, steps - n_bc)
    rows = concat_rows([bc, tiled])
    meta = {
        "cabi_recipe": "cloned",
        "policy_source": policy.meta["source"],
        "human_file": os.path.basename(str(human_file)),
        "human_sha256": sha256_file(human_file),
        "bc_steps": bc_steps,
    }
    return rows, meta


# ---- writing ------------------------------------------------------------------------------------


@dataclass
class RebuildResult:
    path: Path
    rows: int
    episodes: int
    mean_return: float
    normalized_mean_return: float
    seconds: float
    metadata: dict[str, Any]


def write_rebuilt(
    path: str | os.PathLike, spec: DatasetSpec, rows: Rows, meta: dict, *, seed: int, seconds: float = 0.0
) -> RebuildResult:
    returns = episode_returns(rows)
    mean = float(returns.mean()) if len(returns) else float("nan")
    metadata = {
        "cabi_recipe": meta.get("cabi_recipe", "?"),
        "cabi_recipe_version": RECIPE_VERSION,
        "cabi_version": __version__,
        "dataset": spec.name,
        "stands_for": spec.d4rl_id,
        "env_id": spec.env_id,
        "seed": int(seed),
        "rows": len(rows["observations"]),
        "episodes": len(returns),
        "mean_episode_return": mean,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **{k: v for k, v in meta.items() if k != "cabi_recipe"},
    }
    out = write_d4rl_file(path, rows, metadata)
    return RebuildResult(
        path=out,
        rows=len(rows["observations"]),
        episodes=len(returns),
        mean_return=mean,
        normalized_mean_return=float(spec.normalized_score(mean)),
        seconds=seconds,
        metadata=metadata,
    )


def default_out_path(spec: DatasetSpec, out_dir: str | os.PathLike | None = None) -> Path:
    return Path(out_dir or rebuilt_dir()) / f"{spec.name}.hdf5"


def rebuild(
    name: str,
    *,
    policy: str | os.PathLike | None = None,
    expert_policy: str | os.PathLike | None = None,
    human_file: str | os.PathLike | None = None,
    steps: int | None = None,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    progress: bool = False,
    sac_kwargs: dict | None = None,
) -> RebuildResult:
    """Rebuild one dataset in one process (no Prefect); ``flows.rebuild`` is the cached version."""
    spec = get_spec(name)
    recipe = recipe_for(spec.name)
    steps = int(steps or default_steps(spec))
    t0 = time.time()
    if recipe == "random":
        rows, meta = rebuild_random(spec, steps, seed, progress)
    elif recipe in ("policy", "adroit-expert"):
        if policy is None:
            raise RebuildError(f"{spec.name} needs --policy FILE (an mlp-policy/1 .npz)")
        rows, meta = rebuild_from_policy(spec, policy, steps, seed, progress=progress)
    elif recipe == "medium-expert":
        if policy is None or expert_policy is None:
            raise RebuildError(f"{spec.name} needs --policy MEDIUM.npz and --expert-policy EXPERT.npz")
        med, mmeta = rebuild_from_policy(get_spec(f"{spec.task}-medium"), policy, steps, seed, progress=progress)
        exp, emeta = rebuild_from_policy(
            get_spec(f"{spec.task}-expert"), expert_policy, steps, seed + 1000, progress=progress
        )
        rows = rebuild_medium_expert(med, exp)
        meta = {"cabi_recipe": "medium-expert", "medium": json.dumps(mmeta), "expert": json.dumps(emeta)}
    elif recipe == "cloned":
        if human_file is None:
            raise RebuildError(f"{spec.name} needs --human-file {spec.task}-v0_demos_clipped.hdf5")
        rows, meta = rebuild_cloned(spec, human_file, steps, seed, progress=progress)
    elif recipe == "medium-replay":
        rows, meta = rebuild_medium_replay(spec, seed=seed, progress=progress, **(sac_kwargs or {}))
    else:
        raise RebuildError(f"{spec.name}: recipe {recipe!r} is not a file rebuild")
    return write_rebuilt(default_out_path(spec, out), spec, rows, meta, seed=seed, seconds=time.time() - t0)
