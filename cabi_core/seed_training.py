"""Several seeds of one run trained as one stacked computation, each still its own run.

The loop is :mod:`cabi_core.training`'s (one loop for a learner or a stack of seeds, one
checkpoint format); the stacked learners and the rule of when stacking pays are in
:mod:`cabi_core.agents`. This module names them together for the callers that think in seeds.
"""

from __future__ import annotations

from cabi_core.agents import FASTER_STACKED_IN_FP32, STACKED, stackable, worth_stacking
from cabi_core.training import train_offline_seeds, train_seeds

__all__ = ["FASTER_STACKED_IN_FP32", "STACKED", "stackable", "train_offline_seeds", "train_seeds", "worth_stacking"]
