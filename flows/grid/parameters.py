"""The grid's parameters: one pydantic model, :class:`GridParams`, the only place they are written.

The Prefect flow's signature (:func:`flows.model_cli.flow_signature`) and the command line
(:mod:`flows.grid.cli`) are both generated from its fields, so a field added here is a flow
parameter, a deployment parameter and a flag at once, with the same type, bounds and default.
The field types are what Prefect publishes as a deployment's parameter schema (enum, minimum,
maximum, pattern), so the server refuses a bad value when a run is created instead of a worker
failing it later.

This module imports none of the other grid modules, so ``deployments.register`` can validate the
deployment table against it without an import cycle.
"""

from __future__ import annotations

import itertools
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from cabi_core.agents import worth_stacking
from cabi_core.datasets.registry import PAPER_DATASETS, canonical_name, get_spec, valid_names
from cabi_core.hardware import resolve_device
from cabi_core.methods import split_method, takes_k
from cabi_core.pipeline.config import Base, CellConfig, CellRequest, DeviceSetting, Preset
from cabi_core.pipeline.train_stage import cell_learner_config
from cabi_core.training.settings import Seed

DATASET_GROUPS = ("paper", "mujoco", "adroit")
DATASET_CHOICES: tuple[str, ...] = (*DATASET_GROUPS, *valid_names())

DatasetName = Literal[DATASET_CHOICES]  # type: ignore[valid-type]
KeepPercent = Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)]
RealRatio = Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]


def _known_method(name: str) -> str:
    """A method name as :func:`cabi_core.methods.split_method` reads it, or ``none``."""
    if name != "none":
        split_method(name)
    return name


Method = Annotated[str, AfterValidator(_known_method)]
Horizon = Annotated[int, Field(ge=1)]
Slots = Annotated[int, Field(ge=1)]
Retries = Annotated[int, Field(ge=0)]
PollSeconds = Annotated[float, Field(gt=0, le=600, allow_inf_nan=False)]
StuckSeconds = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class GridError(Exception):
    """A grid that cannot run as asked or whose cells failed: one line for the user, no traceback."""


def known_dataset(name: Any) -> Any:
    """A dataset name or group in its canonical spelling; an unknown one is refused by name."""
    if not isinstance(name, str):
        return name
    key = canonical_name(name)
    if key not in DATASET_CHOICES:
        raise ValueError(
            f"unknown dataset {name!r}; groups: {', '.join(DATASET_GROUPS)}; "
            f"names: {', '.join(DATASET_CHOICES[len(DATASET_GROUPS) :])}"
        )
    return key


def expand_datasets(names: list[str]) -> list[str]:
    """Dataset names, with the groups 'paper' (all 27), 'mujoco' (15) and 'adroit' (12)."""
    out: list[str] = []
    for name in names:
        if name in DATASET_GROUPS:
            specs = [get_spec(n) for n in PAPER_DATASETS]
            out += [s.name for s in specs if name == "paper" or s.domain == name]
        else:
            out.append(get_spec(canonical_name(name)).name)
    return list(dict.fromkeys(out))


class GridParams(BaseModel):
    """The grid's parameters, validated together before any cell starts."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    datasets: list[DatasetName] = Field(["paper"], min_length=1, description="names or groups: paper, mujoco, adroit")
    seeds: list[Seed] = Field([0, 1, 2, 3, 4], min_length=1)
    base: Base | None = Field(None, description="None: the paper's per-domain learner")
    learners: dict[DatasetName, Base] = Field(
        default_factory=dict, description="per-dataset base learner, over base (e.g. door-human: iql)"
    )
    methods: list[Method] = Field(["cabi"], min_length=1)
    preset: Preset = "paper"
    k: list[KeepPercent] | None = Field(None, description="k values to sweep (None: the method's default)")
    dataset_k: dict[DatasetName, list[KeepPercent]] = Field(
        default_factory=dict, description="per-dataset k values to sweep, over k (e.g. halfcheetah-random: [0, 10, 20])"
    )
    eta: list[RealRatio] | None = Field(None, description="η values to sweep (None: Table 7)")
    horizon: Horizon | None = Field(None, description="forward and backward horizon (None: Table 7)")
    overrides: dict[str, Any] = Field(
        default_factory=dict, description="settings over the preset, {section: {key: value}}, as flows.single's --set"
    )
    dataset_overrides: dict[DatasetName, dict[str, Any]] = Field(
        default_factory=dict,
        description="per-dataset settings over overrides, {dataset: {section: {key: value}}} (e.g. a large "
        "set's epochs)",
    )
    root: str | None = Field(None, description="artefact root (None: $CABI_ROOT or the user data dir)")
    dataset_dir: str | None = Field(None, description="folder with D4RL files")
    parallelism: Slots | None = Field(
        None, description="cells at a time (inline default 1: more share one process's random generators)"
    )
    mode: Literal["inline", "dispatch"] = Field(
        "inline", description="dispatch: each cell is a run of cell_deployment, taken by any worker on the pool"
    )
    cell_deployment: str = "cabi-cell/cell"
    cell_retries: Retries = Field(2, description="new runs for a cell whose run Crashed or was failed by the API")
    poll_seconds: PollSeconds = Field(10.0, description="dispatch: how often the cells' runs are read")
    stuck_seconds: StuckSeconds = Field(
        600.0,
        description="dispatch: a run Pending this long (its worker died "
        "while submitting it) is given up and created again",
    )
    lost_seconds: StuckSeconds = Field(
        150.0,
        description="dispatch: a run an earlier grid left Running without "
        "a heartbeat this long (its machine or server stopped; workers beat every "
        "30 s) is marked Crashed and created again",
    )
    seed_layout: Literal["single", "stacked"] = Field(
        "single", description="stacked: the seeds of one dataset and method train together (TD3_BC, IQL)"
    )
    seed_precision: Literal["fp32", "bf16"] = Field("fp32", description="the stacked learners' precision")
    seeds_deployment: str = "cabi-seeds/seeds"
    device: DeviceSetting = Field(
        "auto", description="where each cell computes: auto (a CUDA GPU when its machine has one), cpu, cuda[:N]"
    )
    record_episode: bool = Field(
        False, description="render one episode of each cell's final evaluation as a GIF (MuJoCo and Adroit cells)"
    )

    @field_validator("datasets", mode="before")
    @classmethod
    def _dataset_names(cls, names: Any) -> Any:
        return [known_dataset(n) for n in names] if isinstance(names, list) else names

    @field_validator("learners", mode="before")
    @classmethod
    def _learner_datasets(cls, learners: Any) -> Any:
        return {known_dataset(n): b for n, b in learners.items()} if isinstance(learners, dict) else learners

    @field_validator("dataset_k", "dataset_overrides", mode="before")
    @classmethod
    def _per_dataset_keys(cls, per_dataset: Any) -> Any:
        return {known_dataset(n): v for n, v in per_dataset.items()} if isinstance(per_dataset, dict) else per_dataset

    @field_validator("seeds")
    @classmethod
    def _distinct(cls, seeds: list[int]) -> list[int]:
        return list(dict.fromkeys(seeds))

    @model_validator(mode="after")
    def _device_here(self) -> GridParams:
        """An inline grid computes on this machine, so a device it lacks is refused before any cell
        starts; a dispatched grid's cells resolve the setting on the workers that take them."""
        if self.mode == "inline":
            resolve_device(self.device)
        return self

    @model_validator(mode="after")
    def _recordable(self) -> GridParams:
        """A dataset without a renderer is refused here; whether a machine renders is each
        cell's run's first check, on the machine that takes it."""
        toys = [d for d in expand_datasets(self.datasets) if get_spec(d).domain == "toy"]
        if self.record_episode and toys:
            raise ValueError(f"record_episode: {', '.join(toys)} has no renderer (MuJoCo and Adroit cells only)")
        return self

    @model_validator(mode="after")
    def _cells_resolve(self) -> GridParams:
        self.cells()  # every cell must resolve (unknown dataset, bad k/η, …) before anything runs
        return self

    def cells(self) -> list[CellConfig]:
        datasets = expand_datasets(self.datasets)
        etas: list[float | None] = list(self.eta) if self.eta else [None]
        cells = []
        learners = {expand_datasets([name])[0]: base for name, base in self.learners.items()}
        k_of = {expand_datasets([name])[0]: ks for name, ks in self.dataset_k.items()}
        settings_of = {expand_datasets([name])[0]: o for name, o in self.dataset_overrides.items()}
        for field, named in (("dataset_k", k_of), ("dataset_overrides", settings_of)):
            unknown = sorted(set(named) - set(datasets))
            if unknown:
                raise ValueError(f"{field} names datasets the grid does not run: {', '.join(unknown)}")
        combos = [
            (task, *combo)
            for task in datasets
            for combo in itertools.product(self.methods, _k_values(k_of.get(task) or self.k), etas, self.seeds)
        ]
        for task, method, k, eta, seed in combos:
            k_here = k if method != "none" and takes_k(method) else None
            request = CellRequest(
                task=task,
                seed=seed,
                base=learners.get(task, self.base),
                method=method,
                preset=self.preset,
                k=k_here,
                eta=eta,
                horizon=self.horizon,
                overrides=_merged_overrides(self.overrides, settings_of.get(task, {})),
            )
            cells.append(request.resolve())
        return list({c.model_dump_json(): c for c in cells}.values())

    def units(self) -> list[list[CellConfig]]:
        """What runs as one flow: a cell, or (``seed_layout='stacked'``) the cells that differ
        only in their seed, when their learner can be stacked. Caching stays per cell either way."""
        if self.seed_layout == "single":
            return [[c] for c in self.cells()]
        groups: dict[str, list[CellConfig]] = {}
        for cell in self.cells():
            stack = can_stack(cell, self.seed_precision)
            key = cell.model_copy(update={"seed": 0}).model_dump_json() if stack else cell.model_dump_json()
            groups.setdefault(key, []).append(cell)
        return interleave_datasets(list(groups.values()))


def interleave_datasets(units: list[list[CellConfig]]) -> list[list[CellConfig]]:
    """The units in turns of their datasets (a's first, b's first, a's second, …), each dataset's
    in its own order. The k values (and methods) of a dataset and seed share its fitted models, so
    its units started side by side would wait on one another's model stages; units of different
    datasets share nothing and run side by side at full speed."""
    by_task: dict[str, list[list[CellConfig]]] = {}
    for unit in units:
        by_task.setdefault(unit[0].task, []).append(unit)
    turns = itertools.zip_longest(*by_task.values())
    return [unit for turn in turns for unit in turn if unit is not None]


def _merged_overrides(common: dict[str, Any], own: dict[str, Any]) -> dict[str, Any]:
    """A dataset's own settings over the grid's, section by section."""
    merged = {section: dict(values) if isinstance(values, dict) else values for section, values in common.items()}
    for section, values in own.items():
        if isinstance(values, dict) and isinstance(merged.get(section), dict):
            merged[section] = {**merged[section], **values}
        else:
            merged[section] = values
    return merged


def _k_values(ks: list[float] | None) -> list[float | None]:
    """The k values a dataset sweeps; ``[None]`` is the method's own default."""
    return list(ks) if ks else [None]


def can_stack(cell: CellConfig, precision: str = "fp32") -> bool:
    """Whether this cell's seeds gain from training stacked (``cabi_core.agents.stacked``): TD3_BC
    and IQL without actor dropout in either precision, BCQ in bf16 only (its fp32 stack is slower
    than training alone)."""
    if not worth_stacking(cell.base, precision):
        return False
    return getattr(cell_learner_config(cell, get_spec(cell.task).domain), "actor_dropout", 0.0) == 0.0
