"""The typed configuration of one grid cell (dataset × seed × base learner × method × preset).

Everything a cell computes follows from one :class:`CellConfig`, resolved at the edge by
:func:`resolve_cell` from what a user types (task, seed, base, method, preset, k, η, horizon and
free-form overrides). Resolution fills the per-dataset values of the paper's Table 7 (horizons,
real ratio η) and the domain's default learner (BCQ on Adroit, TD3_BC elsewhere), so the config a
stage hashes into its key is always concrete: two spellings of the same experiment share results.

Presets: ``paper`` is the paper's budget (7-member 4×400 ensembles for 100 epochs, 2M imagined
transitions in FIFO, 1M learner updates, evaluation every 5000 steps); ``study`` keeps the
paper's networks and every method setting but cuts the budgets (``STUDY_BUDGETS``) so that a
five-seed comparison of a few datasets fits a few hours of a 2-core machine; ``quick`` is small
networks and budgets for a demo or a test in minutes. Every deviation from the paper is a field.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from cabi_core.agents import LEARNER_NAMES, SPECS, default_preset, learner_overrides_for, resolve_config
from cabi_core.datasets.registry import canonical_name, get_spec
from cabi_core.hardware import DEVICE_PATTERN
from cabi_core.imagination import ImaginationConfig
from cabi_core.methods import METHOD_NAMES, names_own_k, parse_method
from cabi_core.models.cvae import CVAEConfig
from cabi_core.models.dynamics import DynamicsConfig
from cabi_core.training.settings import Seed, TrainSettings

Base = Literal[LEARNER_NAMES]  # type: ignore[valid-type]
Preset = Literal["paper", "study", "quick"]
PRESETS: tuple[str, ...] = get_args(Preset)
METHODS_HELP = " | ".join([*METHOD_NAMES, "ev<K> (e.g. ev20)", "none"])

# Where a cell's models and learner compute: a run setting beside the cell config, not a field of
# it, so it never enters a stage key or a cell id (see tasks/cell.py for why). ``auto`` is
# resolved by cabi_core.hardware.resolve_device on the machine that runs the cell.
DeviceSetting = Annotated[
    str, Field(pattern=DEVICE_PATTERN, description="auto (a CUDA GPU when torch sees one, else the CPU), cpu, cuda[:N]")
]


class CellConfig(BaseModel):
    """One cell, fully resolved; what the stage keys hash."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    task: str
    seed: Seed = 0
    base: Base
    method: str = "cabi"
    preset: Preset = "paper"
    dynamics: DynamicsConfig
    cvae: CVAEConfig
    imagination: ImaginationConfig | None  # None for method 'none' (the plain learner)
    train: TrainSettings

    @field_validator("task")
    @classmethod
    def _known_task(cls, task: str) -> str:
        return get_spec(canonical_name(task)).name

    @property
    def label(self) -> str:
        """A human name for run names and tables: 'hopper-medium/td3_bc/cabi/seed0'."""
        return f"{self.task}/{self.base}/{self.method}/seed{self.seed}"


ADROIT_DYNAMICS_EPOCHS = 80  # the authors' code: 100 epochs, "80 for adroit tasks"


def _paper_parts(domain: str) -> dict[str, Any]:
    epochs = ADROIT_DYNAMICS_EPOCHS if domain == "adroit" else DynamicsConfig().epochs
    return {
        "dynamics": DynamicsConfig(epochs=epochs),
        "cvae": CVAEConfig(),
        "imagination": {},
        "train": TrainSettings(),
    }


# The study preset's budgets, each a fraction of the paper's (networks and methods unchanged):
# ensembles see ~3.5k (MuJoCo, 100k rows) or ~1k (door-human, 6.7k rows) steps per member instead
# of 100 epochs; the CVAEs keep the authors' 200 steps (already cheap); imagination keeps 10
# rounds of 10^4 start states (1.2·10^5 samples at k = 20 instead of 2·10^6); the learners take
# 2·10^4 updates instead of 10^6, evaluated every 5000 on 5 episodes.
STUDY_BUDGETS: dict[str, Any] = {
    "dynamics_epochs": {"mujoco": 10, "adroit": 40, "toy": 10},
    "cvae": {},
    "imagination": {"rollout_batch": 10_000, "rounds": 10, "capacity": 200_000},
    "train": {"steps": 20_000, "eval_every": 5000, "eval_episodes": 5, "last_evals": 3, "final_eval_episodes": 10},
}


def _study_parts(domain: str) -> dict[str, Any]:
    b = STUDY_BUDGETS
    return {
        "dynamics": DynamicsConfig(epochs=b["dynamics_epochs"][domain]),
        "cvae": CVAEConfig(**b["cvae"]),
        "imagination": dict(b["imagination"]),
        "train": TrainSettings(**b["train"]),
    }


def _quick_parts(base: str) -> dict[str, Any]:
    small = dict(SPECS[base].quick_overrides)
    return {
        "dynamics": DynamicsConfig(ensemble_size=4, num_elites=3, hidden_layers=2, hidden_units=64, epochs=5),
        "cvae": CVAEConfig(hidden_units=64, max_steps=300, eval_every=100),
        "imagination": {"rollout_batch": 500, "rounds": 4, "capacity": 5000},
        "train": TrainSettings(
            steps=1000, eval_every=500, eval_episodes=2, last_evals=2, final_eval_episodes=2, learner_overrides=small
        ),
    }


def default_base(domain: str) -> str:
    """The paper's learner per domain: BCQ on Adroit, TD3_BC on MuJoCo (and the toy set)."""
    return "bcq" if domain == "adroit" else "td3_bc"


class CellRequest(BaseModel):
    """What a user asks for; :meth:`resolve` turns it into a :class:`CellConfig`.

    ``overrides`` is a nested dict merged into the preset (``{"dynamics": {"epochs": 20},
    "train": {"steps": 50000}}``); the named arguments win over it.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    task: str = Field(description="dataset name, e.g. pen-human, hopper-medium, riskworld-random")
    seed: Seed = 0
    base: Base | None = Field(None, description="the base learner (default: BCQ on Adroit, TD3_BC otherwise)")
    method: str = Field("cabi", description=METHODS_HELP)
    preset: Preset = Field("paper", description="paper: the paper's budgets; study and quick: smaller ones")
    k: float | None = Field(None, ge=0, le=100, description="double-check keep percentage")
    eta: float | None = Field(None, gt=0, le=1, description="real ratio (default: Table 7)")
    horizon: int | None = Field(None, ge=1, description="forward and backward horizon (default: Table 7)")
    overrides: dict[str, Any] = Field(
        default_factory=dict, description="settings over the preset, {section: {key: value}}"
    )

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str) -> str:
        method = method.strip().lower()
        if method != "none":
            parse_method(method)
        return method

    @model_validator(mode="after")
    def _k_fits_method(self) -> CellRequest:
        if self.k is not None and self.method == "none":
            raise ValueError("k has no meaning for method 'none' (no imagination)")
        if self.k is not None and names_own_k(self.method):
            raise ValueError(f"method {self.method!r} names its own k; use --method ev with --k")
        return self

    def resolve(self) -> CellConfig:
        spec = get_spec(canonical_name(self.task))
        base = self.base or default_base(spec.domain)
        parts = {
            "paper": lambda: _paper_parts(spec.domain),
            "study": lambda: _study_parts(spec.domain),
            "quick": lambda: _quick_parts(base),
        }[self.preset]()
        parts = {name: _dump(value) for name, value in parts.items()}
        parts = _merge(parts, self.overrides)
        parts["train"] = _learner_choice(parts["train"], base, spec)
        settings = spec.settings(base)
        if self.method == "none":
            parts["imagination"] = None
            parts["train"]["eta"] = 1.0 if self.eta is None else self.eta
            if parts["train"]["eta"] != 1.0:
                raise ValueError("method 'none' trains on real data only: eta must be 1")
        else:
            imagination = {**parts["imagination"], **parse_method(self.method, self.k)}
            horizon_f = self.horizon or imagination.pop("forward_horizon", None) or settings.forward_horizon
            horizon_b = self.horizon or imagination.pop("backward_horizon", None) or settings.backward_horizon
            imagination.update(forward_horizon=horizon_f, backward_horizon=horizon_b)
            parts["imagination"] = imagination
            if self.eta is not None:
                parts["train"]["eta"] = self.eta
            elif "eta" not in self.overrides.get("train", {}):
                parts["train"]["eta"] = settings.real_ratio
            if ImaginationConfig(**imagination).kept_per_step() == 0:
                # k = 0 (Table 6's first column) admits no imagined sample: the plain learner
                if self.eta is not None and self.eta != 1.0:
                    raise ValueError("k = 0 keeps no imagined samples, so eta must be 1")
                parts["train"]["eta"] = 1.0
        return CellConfig(task=spec.name, seed=self.seed, base=base, method=self.method, preset=self.preset, **parts)


def _learner_choice(train: dict[str, Any], base: str, spec: Any) -> dict[str, Any]:
    """The learner preset named, and its source's settings for this dataset under the user's."""
    preset = train.get("learner_preset") or default_preset(base, spec.domain)
    try:
        resolve_config(base, preset)  # an unknown preset is refused here, before any stage runs
    except KeyError as err:
        raise ValueError(err.args[0]) from None
    overrides = learner_overrides_for(base, preset, spec.name, train.get("learner_overrides", {}))
    return {**train, "learner_preset": preset, "learner_overrides": overrides}


def _dump(value: Any) -> Any:
    return value.model_dump(mode="json") if isinstance(value, BaseModel) else dict(value)


def _merge(base: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Nested dict merge; an override key that the preset does not have is an error."""
    out = dict(base)
    for key, value in overrides.items():
        if key not in out:
            raise ValueError(f"unknown override {key!r}; known: {sorted(out)}")
        if isinstance(value, Mapping) and isinstance(out[key], Mapping) and key != "learner_overrides":
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out
