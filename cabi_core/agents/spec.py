"""What the library knows of a base learner, declared once in the learner's own module.

Every list of learners elsewhere (the config's ``Base`` choices, each command line's ``--base``,
the quick preset's small networks, which learners stack and whether stacking pays in fp32, the
default preset of a CABI cell, the settings page's rows) is read from these specs, so a learner
is added by writing its module with a ``SPEC`` and naming that module once in
:mod:`cabi_core.agents`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from cabi_core.agents.base import Learner, LearnerConfig


@dataclass(frozen=True)
class LearnerSpec:
    """One base learner: its classes, presets, and how the pipeline treats it."""

    name: str  #: the name configs, stores and command lines use (``td3_bc``)
    label: str  #: the name tables print (``TD3_BC``)
    learner: type[Learner]
    config: type[LearnerConfig]
    presets: Mapping[str, LearnerConfig]
    #: the preset a CABI cell trains with when none is named, per domain (``"*"``: every other)
    default_presets: Mapping[str, str]
    #: several seeds as one computation (``None``: each seed trains alone)
    stacked: type | None = None
    #: whether the fp32 stack beats separate seeds (a bf16 stack is asked for explicitly)
    faster_stacked_in_fp32: bool = False
    #: learner settings of the ``quick`` cell preset (smaller networks where the learner's are large)
    quick_overrides: Mapping[str, Any] = field(default_factory=dict)
    #: settings a preset's source changes for one dataset: {preset: {dataset: {setting: value}}}
    dataset_overrides: Mapping[str, Mapping[str, Mapping[str, Any]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.default_presets.values()) - set(self.presets))
        if "*" not in self.default_presets or unknown:
            raise ValueError(f"{self.name}: default_presets needs '*' and known presets (unknown: {unknown})")

    def default_preset(self, domain: str) -> str:
        return self.default_presets.get(domain, self.default_presets["*"])
