"""Whether a checkpointed learner state fits the learner it would be loaded into.

A checkpoint names its run (settings, seed, inputs), but not the code's network layout: a learner
whose networks changed shape or gained a module without a new setting finds its own run's
checkpoint, and ``load_state_dict`` would fail on every rerun, or half-load before failing. The
networks are compared before anything is loaded, so such a checkpoint is set aside and training
starts over. Optimiser states are not compared: a fresh optimiser has no per-parameter state yet,
and its parameters follow the modules'.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from cabi_core.agents import Learner
from cabi_core.training.checkpoint import previous_generation, set_aside

log = logging.getLogger("cabi.checkpoint")


def first_difference(saved: Any, fresh: Any, where: str = "") -> str | None:
    """Where two states differ in keys or tensor shapes and dtypes (values are not compared);
    None when every tensor of ``fresh`` has its counterpart in ``saved``."""
    if isinstance(fresh, Mapping):
        if not isinstance(saved, Mapping):
            return f"{where or 'the state'} is not a mapping"
        missing, extra = sorted(set(fresh) - set(saved), key=str), sorted(set(saved) - set(fresh), key=str)
        if missing or extra:
            return f"{where or 'the state'}: missing {missing}, unexpected {extra}"
        for key in fresh:
            found = first_difference(saved[key], fresh[key], f"{where}.{key}" if where else str(key))
            if found:
                return found
        return None
    if isinstance(fresh, torch.Tensor):
        if not isinstance(saved, torch.Tensor):
            return f"{where} is not a tensor"
        if saved.shape != fresh.shape or saved.dtype != fresh.dtype:
            return f"{where} is {tuple(saved.shape)} {saved.dtype}, the learner has {tuple(fresh.shape)} {fresh.dtype}"
    return None


def misfit(state: Mapping[str, Any], learner: Learner) -> str | None:
    """Why a checkpoint's learner entry cannot be loaded into ``learner``; None when it can."""
    saved = state.get("learner")
    if not isinstance(saved, Mapping) or "modules" not in saved:
        return "it holds no learner networks"
    if saved.get("name") != learner.name:
        return f"it holds a {saved.get('name')!r} learner, not {learner.name!r}"
    return first_difference(saved["modules"], learner.state_dict()["modules"], "modules")


def fitting_states(
    states: list[dict[str, Any]] | None, learners: Sequence[Learner], paths: Sequence[Path]
) -> list[dict[str, Any]] | None:
    """``states`` when each fits its learner; else every seed's checkpoint (both generations) is
    set aside as ``<file>.misfit``, with a warning saying why, and None: every seed starts over,
    since seeds trained together continue from one common step."""
    if states is None:
        return None
    reasons = [(path, misfit(state, learner)) for state, learner, path in zip(states, learners, paths, strict=True)]
    bad = [(path, why) for path, why in reasons if why]
    if not bad:
        return states
    for path, why in bad:
        log.warning("checkpoint %s does not fit the learner: %s", path, why)
    for path in paths:
        for candidate in (path, previous_generation(path)):
            if candidate.exists():
                set_aside(candidate, "misfit", f"checkpoint {candidate} cannot be continued")
    return None
