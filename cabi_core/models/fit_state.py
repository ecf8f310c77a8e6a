"""The dynamics fit's loop state, and its checkpoint: a fit killed mid-way continues where it was.

An ensemble at the paper's size trains for half an hour to hours on 2 cores, and one epoch of a
10⁶-row dataset takes about ten minutes, so the fit checkpoints between batches (every
``every_s`` seconds of training), not only between epochs. The checkpoint holds the network, the
optimiser and the learning-rate schedule, the batch generator's state at the start of the
current epoch (the epoch's bootstrap order is drawn again from it and the batches already
trained are skipped) and everything the loop has gathered: each member's best snapshot, the
curves, the early-stopping count. A resumed fit therefore ends with the same weights, elites and
curves as one never interrupted, to the bit (the tests check it).

A checkpoint names the fit it belongs to by its caller's ``run`` info, which must tell fits
apart: the pipeline gives the stage's key, which changes with the fit's settings and whenever
its data are committed anew (the file itself lives in its seed's and direction's slot). A file
of another fit, or one that does not load, is set aside beside it with a warning and the fit
starts from the beginning.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from cabi_core.training.checkpoint import UnreadableCheckpoint, load_checkpoint, save_checkpoint, set_aside

FORMAT = "cabi-dynamics-fit/1"

# How often a fit checkpoints (seconds of training), unless its caller says otherwise: a kill
# loses at most this much work. A checkpoint at the paper's size (7 members, 4 x 400 units: the
# network, Adam's two moments and the seven snapshots) is 57 MB and took 0.27 s to write
# (median of 5, fsync included) on a 2-core AMD EPYC with AVX2, i.e. under 0.5 % of the fit.
DEFAULT_EVERY_S = 60.0


def checkpoint_interval() -> float:
    """Seconds between a fit's checkpoints: ``$CABI_FIT_CHECKPOINT_SECONDS`` (0 checkpoints after
    every batch, as the kill tests do), else ``DEFAULT_EVERY_S``."""
    raw = os.environ.get("CABI_FIT_CHECKPOINT_SECONDS")
    if raw is None:
        return DEFAULT_EVERY_S
    try:
        seconds = float(raw)
    except ValueError:
        raise ValueError(f"CABI_FIT_CHECKPOINT_SECONDS must be a number of seconds, got {raw!r}") from None
    if seconds < 0:
        raise ValueError(f"CABI_FIT_CHECKPOINT_SECONDS must be >= 0, got {seconds}")
    return seconds


def stage_run(stage_key: str) -> dict[str, Any]:
    """The run info a pipeline stage's fit checkpoints under: its stage key."""
    return {"stage_key": stage_key}


@dataclass
class FitState:
    """What the fitting loop carries from one batch to the next, besides the torch objects."""

    best: list[float]  # per member, the hold-out MSE of its kept snapshot
    best_epoch: list[int]
    snapshots: list[dict[str, torch.Tensor]]  # per member, its weights at its best epoch
    epoch: int = 0
    batch: int = 0  # batches of ``epoch`` already trained
    loss_sum: float = 0.0  # over those batches
    samples: int = 0  # rows trained on, all epochs
    seconds: float = 0.0  # training time before this process took the fit over
    stale: int = 0  # epochs in a row with no member improving
    stopped: bool = False  # early stopping has ended the fit
    train_curve: list[float] = field(default_factory=list)
    holdout_curve: list[list[float]] = field(default_factory=list)
    resumed_from: list[list[int]] = field(default_factory=list)  # [epoch, batch] of each resume


@dataclass
class FitCheckpoint:
    """Where a fit keeps its checkpoint and which fit it is (see the module's docstring)."""

    path: Path
    run: dict[str, Any]
    every_s: float = DEFAULT_EVERY_S
    _last: float = field(default_factory=time.monotonic, repr=False)

    def due(self) -> bool:
        return time.monotonic() - self._last >= self.every_s

    def save(
        self,
        state: FitState,
        net: torch.nn.Module,
        optimiser: torch.optim.Optimizer,
        scheduler: Any,
        epoch_rng: torch.Tensor,
        seconds: float,
    ) -> None:
        """Write the loop's state; ``epoch_rng`` is the batch generator's state at the epoch's
        start, ``seconds`` the training time so far."""
        loop = {f.name: getattr(state, f.name) for f in fields(state)} | {"seconds": seconds}
        save_checkpoint(
            {
                "format": FORMAT,
                "run": self.run,
                "loop": loop,
                "network": net.state_dict(),
                "optimiser": optimiser.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch_rng": epoch_rng,
            },
            self.path,
        )
        self._last = time.monotonic()

    def restore(
        self, net: torch.nn.Module, optimiser: torch.optim.Optimizer, scheduler: Any
    ) -> tuple[FitState, torch.Tensor] | None:
        """Load this fit's checkpoint into ``net``, ``optimiser`` and ``scheduler``; the loop's
        state and the epoch's generator state, or None (no usable checkpoint: start afresh)."""
        saved = self._usable()
        if saved is None:
            return None
        device = next(net.parameters()).device
        net.load_state_dict(saved["network"])
        optimiser.load_state_dict(saved["optimiser"])
        scheduler.load_state_dict(saved["scheduler"])
        loop = dict(saved["loop"])
        loop["snapshots"] = [{k: v.to(device) for k, v in snap.items()} for snap in loop["snapshots"]]
        state = FitState(**loop)
        state.resumed_from.append([state.epoch, state.batch])
        return state, saved["epoch_rng"]

    def _usable(self) -> dict[str, Any] | None:
        if not self.path.exists():
            return None
        try:
            saved = load_checkpoint(self.path)
        except UnreadableCheckpoint as err:
            set_aside(self.path, "unreadable", str(err), "the fit starts from its first epoch")
            return None
        if saved.get("format") != FORMAT or saved.get("run") != self.run:
            why = f"{self.path} is another fit's checkpoint ({saved.get('run')} vs {self.run})"
            set_aside(self.path, "stale", why, "the fit starts from its first epoch")
            return None
        return saved
