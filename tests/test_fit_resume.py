"""A dynamics fit killed mid-way continues from its checkpoint to the very result of a fit never
interrupted: the same weights, elites and curves, to the bit; another fit's file or a damaged one
is set aside and the fit starts from its first epoch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cabi_core.models.dynamics import DynamicsConfig, fit_dynamics
from cabi_core.models.fit_state import FitCheckpoint, checkpoint_interval
from tests.helpers import linear_gaussian

# 1500 rows: 301 held out, 1199 trained on in 5 batches of 256 per epoch
CFG = DynamicsConfig(ensemble_size=4, num_elites=2, hidden_layers=2, hidden_units=32, epochs=5, batch_size=256)
DATA = linear_gaussian(1500, noise=0.05, seed=4)
RUN = {"stage_key": "k1"}


class Killed(Exception):
    """Stands for the process dying right after a checkpoint was written."""


class DiesAfter(FitCheckpoint):
    """A checkpoint after every batch; the fit dies once ``saves`` have been written."""

    def __init__(self, path: Path, saves: int) -> None:
        super().__init__(path, RUN, every_s=0.0)
        self.left = saves

    def save(self, *args, **kwargs) -> None:
        super().save(*args, **kwargs)
        self.left -= 1
        if self.left == 0:
            raise Killed


@pytest.fixture(scope="module")
def uninterrupted():
    return fit_dynamics(DATA, "forward", CFG, seed=2)


def assert_same_fit(a, b) -> None:
    (model_a, report_a), (model_b, report_b) = a, b
    for (name, x), y in zip(model_a.network.state_dict().items(), model_b.network.state_dict().values(), strict=True):
        assert torch.equal(x, y), name
    assert model_a.elites == model_b.elites
    assert report_a.best_holdout_mse == report_b.best_holdout_mse
    assert report_a.holdout_mse == report_b.holdout_mse
    assert report_a.train_loss == report_b.train_loss
    assert report_a.best_epoch == report_b.best_epoch
    assert report_a.epochs_run == report_b.epochs_run


@pytest.mark.parametrize(
    "saves, resumed_at",
    [
        (8, [1, 2]),  # epoch 0 is 5 batches and its end (6 saves); 2 batches into epoch 1
        (11, [1, 5]),  # every batch of epoch 1 trained, its end not reached
        (12, [2, 0]),  # at the boundary of epochs 1 and 2
        (17, [2, 5]),
    ],
)
def test_a_killed_fit_continues_to_the_uninterrupted_result(tmp_path, uninterrupted, saves, resumed_at):
    path = tmp_path / "fit.pt"
    with pytest.raises(Killed):
        fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=DiesAfter(path, saves))
    assert path.exists()
    resumed = fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=FitCheckpoint(path, RUN, every_s=0.0))
    assert resumed[1].resumed_from == [resumed_at]
    assert_same_fit(resumed, uninterrupted)


def test_a_fit_killed_twice_continues_both_times(tmp_path, uninterrupted):
    path = tmp_path / "fit.pt"
    with pytest.raises(Killed):
        fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=DiesAfter(path, 3))
    with pytest.raises(Killed):
        fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=DiesAfter(path, 10))
    resumed = fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=FitCheckpoint(path, RUN))
    assert resumed[1].resumed_from == [[0, 3], [2, 1]]
    assert_same_fit(resumed, uninterrupted)


def test_early_stopping_carries_over_a_resume(tmp_path):
    """The count of epochs without progress is part of the state: a fit that stops early stops at
    the same epoch after a resume."""
    cfg = CFG.model_copy(update={"epochs": 40, "early_stop_patience": 1, "lr": 3e-2})
    whole = fit_dynamics(DATA, "forward", cfg, seed=0)
    assert whole[1].epochs_run < cfg.epochs  # it did stop early
    path = tmp_path / "fit.pt"
    with pytest.raises(Killed):
        fit_dynamics(DATA, "forward", cfg, seed=0, checkpoint=DiesAfter(path, 6 * (whole[1].epochs_run - 1)))
    resumed = fit_dynamics(DATA, "forward", cfg, seed=0, checkpoint=FitCheckpoint(path, RUN))
    assert resumed[1].resumed_from == [[whole[1].epochs_run - 1, 0]]
    assert_same_fit(resumed, whole)


def test_another_fits_checkpoint_is_set_aside(tmp_path, uninterrupted, caplog):
    path = tmp_path / "fit.pt"
    with pytest.raises(Killed):
        fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=DiesAfter(path, 8))
    other = FitCheckpoint(path, {"stage_key": "k2"})  # inputs recomputed since: a new key
    fresh = fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=other)
    assert fresh[1].resumed_from == []
    assert (tmp_path / "fit.pt.stale").exists()
    assert "another fit's checkpoint" in caplog.text
    assert_same_fit(fresh, uninterrupted)


def test_a_damaged_checkpoint_is_set_aside(tmp_path, uninterrupted, caplog):
    path = tmp_path / "fit.pt"
    with pytest.raises(Killed):
        fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=DiesAfter(path, 8))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte inside a tensor
    path.write_bytes(bytes(data))
    fresh = fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=FitCheckpoint(path, RUN))
    assert fresh[1].resumed_from == []
    assert (tmp_path / "fit.pt.unreadable").exists()
    assert "does not match its checksum" in caplog.text
    assert_same_fit(fresh, uninterrupted)


def test_a_checkpoint_waits_for_its_interval(tmp_path):
    """With the default interval a short fit writes nothing: checkpoints cost time only where a
    kill would cost more."""
    path = tmp_path / "fit.pt"
    fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=FitCheckpoint(path, RUN, every_s=3600.0))
    assert not path.exists()


def test_the_interval_is_read_from_the_environment(monkeypatch):
    monkeypatch.delenv("CABI_FIT_CHECKPOINT_SECONDS", raising=False)
    assert checkpoint_interval() == 60.0
    monkeypatch.setenv("CABI_FIT_CHECKPOINT_SECONDS", "0")
    assert checkpoint_interval() == 0.0
    for bad in ("soon", "-1"):
        monkeypatch.setenv("CABI_FIT_CHECKPOINT_SECONDS", bad)
        with pytest.raises(ValueError, match="CABI_FIT_CHECKPOINT_SECONDS"):
            checkpoint_interval()


def test_resumed_curves_are_numbers_not_tensors(tmp_path):
    """The report goes into a group's JSON attrs, so what a checkpoint restores must stay plain."""
    path = tmp_path / "fit.pt"
    with pytest.raises(Killed):
        fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=DiesAfter(path, 13))
    _, report = fit_dynamics(DATA, "forward", CFG, seed=2, checkpoint=FitCheckpoint(path, RUN))
    import json

    json.dumps(report.to_dict())
    assert np.isfinite(report.seconds) and report.seconds > 0
