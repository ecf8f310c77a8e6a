"""The three model-free base learners CABI is measured through, behind one small interface.

    learner = make_learner("td3_bc", obs_dim, act_dim, "cabi_code", seed=0)
    learner.prepare(real_transitions, episode_returns)   # state stats / reward scale, real data only
    metrics = learner.update(batch)                      # one gradient step on a Batch
    actions = learner.act(observations)                  # deterministic evaluation policy
    state = learner.state_dict()                         # everything needed to continue exactly

``config`` may be a preset name (see ``PRESETS``), a dict of overrides on the default config,
a config object, or None for the default. One module per learner (td3_bc, bcq, iql), each ending
with its :class:`~cabi_core.agents.spec.LearnerSpec`: its classes, presets, stacked form
(``TD3BCSeeds`` …, several seeds as one computation) and defaults. ``SPECS`` below is the one list
of learners every other part of the library reads.

:func:`choose_learner` is the one rule for which preset and settings a run trains with, shared by
the cell config (which writes the choice into its key) and the learner-alone flow.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from cabi_core.agents import bcq, iql, td3_bc
from cabi_core.agents.base import Batch, Learner, LearnerConfig
from cabi_core.agents.bcq import BCQ, BCQConfig
from cabi_core.agents.iql import IQL, IQLConfig
from cabi_core.agents.spec import LearnerSpec
from cabi_core.agents.td3_bc import TD3BC, TD3BCConfig

#: every base learner, by name: the one registration a new learner's module needs
SPECS: dict[str, LearnerSpec] = {spec.name: spec for spec in (td3_bc.SPEC, bcq.SPEC, iql.SPEC)}
LEARNER_NAMES: tuple[str, ...] = tuple(SPECS)

LEARNERS: dict[str, tuple[type[Learner], type[LearnerConfig]]] = {n: (s.learner, s.config) for n, s in SPECS.items()}
PRESETS: dict[str, Mapping[str, LearnerConfig]] = {n: s.presets for n, s in SPECS.items()}
DEFAULT_PRESET = {n: s.default_preset("*") for n, s in SPECS.items()}
#: learner name → its stacked implementation (several seeds as one computation)
STACKED: dict[str, type] = {n: s.stacked for n, s in SPECS.items() if s.stacked is not None}


def stackable(name: str) -> bool:
    return name in STACKED


def worth_stacking(name: str, precision: str) -> bool:
    """Whether training this learner's seeds stacked in ``precision`` is faster than alone."""
    return stackable(name) and (precision == "bf16" or SPECS[name].faster_stacked_in_fp32)


def default_preset(base: str, domain: str) -> str:
    """The learner preset a CABI cell trains with when none is named (the spec's, per domain).

    A plain learner (method none, k = 0) takes the same preset as its CABI cells, so X and CABI+X
    differ by the imagined data alone.
    """
    return SPECS[base].default_preset(domain)


def dataset_overrides(base: str, preset: str, task: str) -> dict[str, Any]:
    """Settings a preset's source changes for one dataset (e.g. the authors' KL weight on pen-human)."""
    return dict(SPECS[base].dataset_overrides.get(preset, {}).get(task, {}))


def learner_overrides_for(
    base: str, preset: str, task: str, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The preset's per-dataset settings under the user's ``overrides`` (the user's win)."""
    return {**dataset_overrides(base, preset, task), **dict(overrides or {})}


def choose_learner(
    base: str, domain: str, task: str, preset: str | None = None, overrides: Mapping[str, Any] | None = None
) -> tuple[str, LearnerConfig]:
    """The preset (``preset`` or the domain's default) and the learner config a run trains with
    on dataset ``task``: the preset, its source's settings for the dataset, the user's overrides.
    Overrides that already hold the dataset's settings (a resolved cell's) give the same config."""
    preset = preset or default_preset(base, domain)
    return preset, resolve_config(base, preset, **learner_overrides_for(base, preset, task, overrides))


def resolve_config(
    name: str,
    config: str | Mapping[str, Any] | LearnerConfig | None = None,
    **overrides: Any,
) -> LearnerConfig:
    """A learner's config from a preset name, a dict of settings, a config object or None."""
    if name not in LEARNERS:
        raise KeyError(f"unknown learner {name!r}; choose from {sorted(LEARNERS)}")
    _, config_cls = LEARNERS[name]
    if config is None:
        config = DEFAULT_PRESET[name]
    if isinstance(config, str):
        try:
            base = PRESETS[name][config]
        except KeyError:
            raise KeyError(f"{name} has no preset {config!r}; presets: {sorted(PRESETS[name])}") from None
    elif isinstance(config, Mapping):
        base = config_cls(**config)
    elif isinstance(config, config_cls):
        base = config
    else:
        raise TypeError(f"config for {name} must be a preset name, dict or {config_cls.__name__}")
    if not overrides:
        return base
    # validated (model_copy(update=) would skip validation and keep e.g. lists for tuple fields)
    return type(base).model_validate({**base.model_dump(), **overrides})


def make_learner(
    name: str,
    obs_dim: int,
    act_dim: int,
    config: str | Mapping[str, Any] | LearnerConfig | None = None,
    seed: int = 0,
) -> Learner:
    """Build a learner with its networks initialised from ``seed`` (the global torch RNG is
    seeded here, so call this before seeding the training RNGs)."""
    cls, _ = LEARNERS.get(name, (None, None))
    cfg = resolve_config(name, config)
    # validate overrides through the config class (model_copy(update=) skips validation)
    cfg = type(cfg).model_validate(cfg.model_dump())
    torch.manual_seed(seed)
    return cls(obs_dim, act_dim, cfg)  # type: ignore[misc]


__all__ = [
    "BCQ",
    "DEFAULT_PRESET",
    "IQL",
    "LEARNERS",
    "LEARNER_NAMES",
    "PRESETS",
    "SPECS",
    "STACKED",
    "TD3BC",
    "BCQConfig",
    "Batch",
    "IQLConfig",
    "Learner",
    "LearnerConfig",
    "LearnerSpec",
    "TD3BCConfig",
    "choose_learner",
    "dataset_overrides",
    "default_preset",
    "learner_overrides_for",
    "make_learner",
    "resolve_config",
    "stackable",
    "worth_stacking",
]
