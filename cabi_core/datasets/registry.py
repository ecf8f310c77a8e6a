"""The registry of the paper's 27 D4RL datasets (plus the toy ``riskworld-random``).

One :class:`DatasetSpec` per dataset carries everything the rest of the library needs to know
about it without opening a file: the D4RL id, file name and URL, the gymnasium evaluation env,
dims, episode horizon, the D4RL reference scores (for the normalised score) and the CABI
per-base-learner settings of the paper's appendix Table 7 (rollout horizons and real-data ratio).

Names follow the paper (``hopper-medium``, ``pen-human``); the D4RL ids (``hopper-medium-v0``)
are accepted everywhere a name is.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

MUJOCO_TASKS = ("halfcheetah", "hopper", "walker2d")
MUJOCO_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")
ADROIT_TASKS = ("pen", "door", "relocate", "hammer")
ADROIT_KINDS = ("human", "cloned", "expert")

# D4RL reference returns (d4rl/infos.py, REF_MIN_SCORE / REF_MAX_SCORE; identical for every
# dataset of a task). Kept even where a random policy here does not reproduce REF_MIN (hopper).
REF_SCORES: dict[str, tuple[float, float]] = {
    "pen": (96.262799, 3076.8331017826877),
    "door": (-56.512833, 2880.5693087298737),
    "relocate": (-6.425911, 4233.877797728884),
    "hammer": (-274.856578, 12794.134825156867),
    "halfcheetah": (-280.178953, 12135.0),
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
}

ENV_IDS = {
    "halfcheetah": "HalfCheetah-v4",
    "hopper": "Hopper-v4",
    "walker2d": "Walker2d-v4",
    "pen": "AdroitHandPen-v1",
    "door": "AdroitHandDoor-v1",
    "relocate": "AdroitHandRelocate-v1",
    "hammer": "AdroitHandHammer-v1",
}

DIMS = {  # (obs_dim, act_dim)
    "halfcheetah": (17, 6),
    "hopper": (11, 3),
    "walker2d": (17, 6),
    "pen": (45, 24),
    "door": (39, 28),
    "relocate": (39, 30),
    "hammer": (46, 26),
}

HORIZONS = {  # episode step limit used for evaluation (and by D4RL's -v0/-v1 envs)
    "halfcheetah": 1000,
    "hopper": 1000,
    "walker2d": 1000,
    "pen": 100,
    "door": 200,
    "relocate": 200,
    "hammer": 200,
}

_MUJOCO_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco/"
_ADROIT_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/hand_dapg/"

# D4RL's own file names for the v0 MuJoCo sets (d4rl/infos.py DATASET_URLS).
_MUJOCO_FILE_KIND = {
    "random": "random",
    "medium": "medium",
    "expert": "expert",
    "medium-replay": "mixed",
    "medium-expert": "medium_expert",
}


def _d4rl_file_name(task: str, kind: str) -> str:
    if task in MUJOCO_TASKS:
        prefix = "walker" if (task == "walker2d" and kind == "medium-replay") else task
        return f"{prefix}_{_MUJOCO_FILE_KIND[kind]}.hdf5"
    if kind == "human":
        return f"{task}-v0_demos_clipped.hdf5"
    if kind == "expert":
        return f"{task}-v0_expert_clipped.hdf5"
    if kind == "cloned":
        return f"{task}-demos-v0-bc-combined.hdf5"
    raise ValueError(f"no D4RL file for {task}-{kind}")


@dataclass(frozen=True)
class LearnerSettings:
    """CABI settings of one (dataset, base learner) cell: appendix Table 7."""

    forward_horizon: int
    backward_horizon: int
    real_ratio: float  # eta: fraction of each mini-batch drawn from the real data
    eta_source: str = ""  # where real_ratio comes from: Table 7, or why it is not in the paper

    @property
    def eta_in_paper(self) -> bool:
        return self.eta_source == TABLE7_SOURCE


# ---- appendix Table 7 ----------------------------------------------------------------------
# The paper's per-dataset settings: one rollout horizon H (forward = backward) and the real-data
# ratio eta of each base learner the paper ran on that dataset (BCQ and IQL on Adroit, TD3_BC and
# IQL on MuJoCo), picked per dataset by grid search over {0.1, 0.3, 0.5, 0.7, 0.9}; k = 20 %.
TABLE7_SOURCE = "paper: appendix Table 7"
TABLE7: dict[str, tuple[int, dict[str, float]]] = {
    "pen-human": (1, {"bcq": 0.7, "iql": 0.5}),
    "door-human": (3, {"bcq": 0.7, "iql": 0.5}),
    "relocate-human": (3, {"bcq": 0.9, "iql": 0.5}),
    "hammer-human": (5, {"bcq": 0.5, "iql": 0.7}),
    "pen-cloned": (1, {"bcq": 0.5, "iql": 0.5}),
    "door-cloned": (3, {"bcq": 0.5, "iql": 0.7}),
    "relocate-cloned": (3, {"bcq": 0.3, "iql": 0.5}),
    "hammer-cloned": (3, {"bcq": 0.5, "iql": 0.7}),
    "pen-expert": (1, {"bcq": 0.7, "iql": 0.9}),
    "door-expert": (3, {"bcq": 0.7, "iql": 0.9}),
    "relocate-expert": (3, {"bcq": 0.9, "iql": 0.7}),
    "hammer-expert": (1, {"bcq": 0.9, "iql": 0.5}),
    "halfcheetah-random": (3, {"td3_bc": 0.7, "iql": 0.7}),
    "hopper-random": (3, {"td3_bc": 0.1, "iql": 0.7}),
    "walker2d-random": (3, {"td3_bc": 0.1, "iql": 0.7}),
    "halfcheetah-medium": (3, {"td3_bc": 0.7, "iql": 0.7}),
    "hopper-medium": (3, {"td3_bc": 0.9, "iql": 0.7}),
    "walker2d-medium": (3, {"td3_bc": 0.7, "iql": 0.9}),
    "halfcheetah-medium-replay": (3, {"td3_bc": 0.5, "iql": 0.7}),
    "hopper-medium-replay": (3, {"td3_bc": 0.7, "iql": 0.7}),
    "walker2d-medium-replay": (3, {"td3_bc": 0.5, "iql": 0.9}),
    "halfcheetah-medium-expert": (3, {"td3_bc": 0.7, "iql": 0.9}),
    "hopper-medium-expert": (3, {"td3_bc": 0.9, "iql": 0.9}),
    "walker2d-medium-expert": (3, {"td3_bc": 0.7, "iql": 0.9}),
    "halfcheetah-expert": (3, {"td3_bc": 0.7, "iql": 0.9}),
    "hopper-expert": (3, {"td3_bc": 0.9, "iql": 0.9}),
    "walker2d-expert": (3, {"td3_bc": 0.7, "iql": 0.9}),
}

# Pairs the paper never ran (BCQ on MuJoCo, TD3_BC on Adroit, every learner on the sets outside
# the paper) take the authors' code default for that learner; IQL is not in the authors' code.
ETA_NOT_IN_PAPER: dict[str, tuple[float, str]] = {
    "td3_bc": (0.7, "not in the paper: the authors' code default (offlinerl/config/algo/td3_bc_config.py)"),
    "bcq": (0.9, "not in the paper: the authors' code default (offlinerl/config/algo/bcq_config.py)"),
    "iql": (0.7, "not in the paper: TD3_BC's code default (IQL is not in the authors' code)"),
}
DEFAULT_HORIZON = 3  # Table 7's horizon for most sets; used where Table 7 has no row


def _table7(name: str) -> dict[str, LearnerSettings]:
    horizon, etas = TABLE7.get(name, (DEFAULT_HORIZON, {}))
    out = {}
    for learner, (fallback, why) in ETA_NOT_IN_PAPER.items():
        eta, source = (etas[learner], TABLE7_SOURCE) if learner in etas else (fallback, why)
        out[learner] = LearnerSettings(horizon, horizon, eta, source)
    return out


@dataclass(frozen=True)
class DatasetSpec:
    """Static facts about one dataset (no file access)."""

    name: str  # paper name, e.g. 'hopper-medium'
    task: str  # 'hopper'
    kind: str  # 'medium'
    domain: str  # 'mujoco' | 'adroit' | 'toy'
    d4rl_id: str | None  # 'hopper-medium-v0' (None for toy sets)
    file_name: str | None  # D4RL's file name, e.g. 'hopper_medium.hdf5'
    url: str | None  # D4RL's official download URL
    env_id: str  # gymnasium id of the evaluation env ('' for RiskWorld: not registered)
    obs_dim: int
    act_dim: int
    horizon: int  # episode step limit
    ref_min: float
    ref_max: float
    learner_settings: Mapping[str, LearnerSettings] = field(default_factory=dict, hash=False)
    minari_id: str | None = None  # e.g. 'D4RL/door/human-v2' (not byte-identical to v0)
    rebuild: str = ""  # how it can be rebuilt offline ('' when it cannot)
    # The action space is [-max_action, max_action] in every dimension: 1 for every MuJoCo and
    # Adroit env (D4RL's Adroit human files were clipped to it); the models, rollout policies and
    # learners squash into it, and a dataset outside it is refused.
    max_action: float = 1.0

    # Convenience accessors for Table 7 -------------------------------------------------------
    def settings(self, learner: str) -> LearnerSettings:
        key = learner.lower().replace("-", "_").replace("+", "_")
        if key not in self.learner_settings:
            raise ValueError(
                f"unknown base learner {learner!r} for {self.name}; valid: {sorted(self.learner_settings)}"
            )
        return self.learner_settings[key]

    def forward_horizon(self, learner: str) -> int:
        return self.settings(learner).forward_horizon

    def backward_horizon(self, learner: str) -> int:
        return self.settings(learner).backward_horizon

    def real_ratio(self, learner: str) -> float:
        return self.settings(learner).real_ratio

    @property
    def can_rebuild(self) -> bool:
        return bool(self.rebuild)

    def normalized_score(self, returns):
        return _normalize(returns, self.ref_min, self.ref_max)


def _rebuild_hint(task: str, kind: str) -> str:
    name = f"{task}-{kind}"
    if kind == "human":
        return ""
    if kind == "random":
        return f"python -m flows.rebuild --task {name}"
    if kind in ("expert", "medium"):
        return f"python -m flows.rebuild --task {name} --policy POLICY.npz"
    if kind == "medium-expert":
        return f"python -m flows.rebuild --task {name} --policy MEDIUM.npz --expert-policy EXPERT.npz"
    if kind == "medium-replay":
        return f"python -m flows.rebuild --task {name}  (trains SAC; hours)"
    if kind == "cloned":
        return f"python -m flows.rebuild --task {name} --human-file {task}-v0_demos_clipped.hdf5"
    return ""


def _make_spec(task: str, kind: str) -> DatasetSpec:
    domain = "mujoco" if task in MUJOCO_TASKS else "adroit"
    base = _MUJOCO_URL if domain == "mujoco" else _ADROIT_URL
    file_name = _d4rl_file_name(task, kind)
    obs_dim, act_dim = DIMS[task]
    ref_min, ref_max = REF_SCORES[task]
    return DatasetSpec(
        name=f"{task}-{kind}",
        task=task,
        kind=kind,
        domain=domain,
        d4rl_id=f"{task}-{kind}-v0",
        file_name=file_name,
        url=base + file_name,
        env_id=ENV_IDS[task],
        obs_dim=obs_dim,
        act_dim=act_dim,
        horizon=HORIZONS[task],
        ref_min=ref_min,
        ref_max=ref_max,
        learner_settings=_table7(f"{task}-{kind}"),
        minari_id=f"D4RL/{task}/{kind}-v2" if domain == "adroit" else None,
        rebuild=_rebuild_hint(task, kind),
    )


_SPECS: dict[str, DatasetSpec] = {
    f"{t}-{k}": _make_spec(t, k) for t, kinds in ((t, MUJOCO_KINDS) for t in MUJOCO_TASKS) for k in kinds
}
_SPECS.update({f"{t}-{k}": _make_spec(t, k) for t in ADROIT_TASKS for k in ADROIT_KINDS})

#: The 27 datasets of the paper, in the paper's order (MuJoCo then Adroit).
PAPER_DATASETS: tuple[str, ...] = tuple(_SPECS)

# Not in D4RL nor the paper: uniform-random sets for the Adroit tasks, so that the random recipe
# covers all 7 tasks. Reachable by name (get_spec), absent from PAPER_DATASETS / all_specs().
for _t in ADROIT_TASKS:
    _SPECS[f"{_t}-random"] = DatasetSpec(
        name=f"{_t}-random",
        task=_t,
        kind="random",
        domain="adroit",
        d4rl_id=None,
        file_name=None,
        url=None,
        env_id=ENV_IDS[_t],
        obs_dim=DIMS[_t][0],
        act_dim=DIMS[_t][1],
        horizon=HORIZONS[_t],
        ref_min=REF_SCORES[_t][0],
        ref_max=REF_SCORES[_t][1],
        learner_settings=_table7(f"{_t}-random"),
        rebuild=f"python -m flows.rebuild --task {_t}-random",
    )
EXTRA_DATASETS: tuple[str, ...] = tuple(n for n in _SPECS if n not in PAPER_DATASETS)

RISKWORLD_NAME = "riskworld-random"
_TOY_CACHE: dict[str, DatasetSpec] = {}


def _riskworld_spec() -> DatasetSpec:
    """Built on first use: the RiskWorld env module is imported lazily (it is optional here)."""
    if RISKWORLD_NAME not in _TOY_CACHE:
        # why: gymnasium (the RiskWorld env) only when the RiskWorld spec is asked for; the registry is read by fast commands
        from cabi_core.envs import riskworld as rw

        env = rw.RiskWorldEnv()
        try:
            assert env.observation_space.shape is not None and env.action_space.shape is not None  # Boxes
            obs_dim = int(np.prod(env.observation_space.shape))
            act_dim = int(np.prod(env.action_space.shape))
            spec_limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
            cfg = getattr(env, "config", None)
            max_action = float(np.max(env.action_space.high))  # type: ignore[attr-defined]
            horizon = int(
                spec_limit
                or getattr(cfg, "horizon", None)
                or getattr(cfg, "max_steps", None)
                or getattr(cfg, "max_episode_steps", None)
                or getattr(env, "max_episode_steps", None)
                or 0
            )
        finally:
            env.close()
        _TOY_CACHE[RISKWORLD_NAME] = DatasetSpec(
            name=RISKWORLD_NAME,
            task="riskworld",
            kind="random",
            domain="toy",
            d4rl_id=None,
            file_name=None,
            url=None,
            env_id="",
            obs_dim=obs_dim,
            act_dim=act_dim,
            horizon=horizon,
            ref_min=float(rw.RISKWORLD_REF_MIN),
            ref_max=float(rw.RISKWORLD_REF_MAX),
            learner_settings=_table7(RISKWORLD_NAME),
            max_action=max_action,
            rebuild="generated on the fly (cabi_core.datasets.riskworld.collect_random_dataset)",
        )
    return _TOY_CACHE[RISKWORLD_NAME]


def valid_names() -> list[str]:
    return [*PAPER_DATASETS, RISKWORLD_NAME, *EXTRA_DATASETS]


def canonical_name(name: str) -> str:
    """'hopper-medium-v0' / 'Hopper-Medium' / 'hopper_medium' → 'hopper-medium'."""
    if not isinstance(name, str):
        raise ValueError(f"dataset name must be a string, got {type(name).__name__}")
    key = name.strip().lower().replace("_", "-")
    for suffix in ("-v0", "-v1", "-v2"):
        if key.endswith(suffix):
            key = key[: -len(suffix)]
            break
    return key


def get_spec(name: str) -> DatasetSpec:
    """The spec of a dataset, by paper name or D4RL id; ValueError listing valid names otherwise."""
    key = canonical_name(name)
    if key in _SPECS:
        return _SPECS[key]
    if key == RISKWORLD_NAME:
        return _riskworld_spec()
    raise ValueError(
        f"unknown dataset {name!r}. Valid names (the D4RL ids '<name>-v0' are accepted too): "
        + ", ".join(valid_names())
    )


def all_specs(include_toy: bool = False) -> list[DatasetSpec]:
    """The 27 paper datasets (and ``riskworld-random`` with ``include_toy=True``)."""
    specs = [_SPECS[n] for n in PAPER_DATASETS]
    if include_toy:
        specs.append(_riskworld_spec())
    return specs


TASKS: tuple[str, ...] = (*MUJOCO_TASKS, *ADROIT_TASKS)


def ref_scores(name_or_task: str) -> tuple[float, float]:
    """(REF_MIN, REF_MAX) for a task ('hopper'), dataset ('hopper-medium') or D4RL id."""
    key = canonical_name(name_or_task)
    if key in REF_SCORES:
        return REF_SCORES[key]
    if key == "riskworld":
        key = RISKWORLD_NAME
    spec = get_spec(key)
    return spec.ref_min, spec.ref_max


def _normalize(returns, ref_min: float, ref_max: float):
    arr = np.asarray(returns, dtype=np.float64)
    score = 100.0 * (arr - ref_min) / (ref_max - ref_min)
    return float(score) if score.ndim == 0 else score


def normalized_score(name_or_task: str, returns):
    """D4RL normalised score 100·(R − REF_MIN)/(REF_MAX − REF_MIN); scalar in, scalar out."""
    lo, hi = ref_scores(name_or_task)
    return _normalize(returns, lo, hi)


def specs_for_task(task: str) -> list[DatasetSpec]:
    task = canonical_name(task)
    return [s for s in all_specs() if s.task == task]


def names_matching(names: Iterable[str]) -> list[str]:
    """Canonicalise a list of names (raises on the first unknown one)."""
    return [get_spec(n).name for n in names]
