"""A damaged or stale checkpoint never blocks training: an unreadable generation (truncated,
overwritten, bytes altered inside a tensor) is set aside with a warning naming the file, and the
run continues from the other generation or from the start; a checkpoint of another run is set
aside too where the caller owns the path (``restart_stale``, the cell's train stage). Either way
the run ends bitwise equal to an undamaged one (CPU, one torch thread)."""

from __future__ import annotations

import logging
import os
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from cabi_core.training.checkpoint import (
    MAGIC,
    UnreadableCheckpoint,
    load_checkpoint,
    previous_generation,
    save_checkpoint,
)
from cabi_core.training.job import train_offline
from cabi_core.training.settings import TrainConfig
from tests.helpers import (
    SEEDS,
    STACK_TRAIN,
    TINY_LEARNERS,
    assert_bitwise_equal,
    bandit_job,
    damage,
    max_gap,
    train_one_seed,
    train_stacked,
    train_tiny,
    weights,
)

torch.set_num_threads(1)


def warnings_of(caplog) -> str:
    return "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)


@pytest.mark.parametrize("how", ["truncate", "garbage", "tensor"])
def test_an_unreadable_checkpoint_is_set_aside_and_training_starts_over(tmp_path, how, caplog):
    full, full_res = train_tiny("td3_bc", None)
    ckpt = tmp_path / "c.pt"
    train_tiny("td3_bc", ckpt, stop_after=40)
    damage(ckpt, how, random.Random(how))
    with pytest.raises(UnreadableCheckpoint, match=str(ckpt)):
        load_checkpoint(ckpt)
    with caplog.at_level(logging.WARNING, logger="cabi.checkpoint"):
        again, res = train_tiny("td3_bc", ckpt)
    said = warnings_of(caplog)
    assert said.startswith(f"{ckpt} ") and f"set aside as {ckpt}.unreadable" in said and "from step 0" in said
    assert "weights_only" not in said  # torch's advice to load unsafely is not passed on
    assert (tmp_path / "c.pt.unreadable").exists()
    assert res.resumed_from is None and res.evals == full_res.evals
    assert_bitwise_equal(full, again)


def test_a_stacked_seed_resumes_from_its_other_generation(tmp_path, caplog):
    full, _, _ = train_stacked(tmp_path / "full")
    _, _, paths = train_stacked(tmp_path / "part", stop_after=40)  # every seed: step 40, previous step 20
    paths[1].write_bytes(b"\0" * 100)  # seed 4's step 40 is lost
    with caplog.at_level(logging.WARNING, logger="cabi.checkpoint"):
        resumed, res, _ = train_stacked(tmp_path / "part")
    assert f"{paths[1]} is not a checkpoint" in warnings_of(caplog)
    assert res[0].resumed_from == 20  # the newest step every seed still has
    for i in range(len(SEEDS)):
        assert max_gap(weights(resumed.member(i)), weights(full.member(i))) == 0.0


def test_a_single_run_continues_the_previous_generation(tmp_path):
    """A stacked seed killed between moving its file to ``.prev`` and writing the new one."""
    _, _, paths = train_stacked(tmp_path, stop_after=20, seeds=[3, 4])
    os.replace(paths[0], previous_generation(paths[0]))
    _, res = train_one_seed(3, ckpt=paths[0])
    assert res.resumed_from == 20


def retrain(ckpt: Path, seed: int, restart_stale: bool):
    """``tests.test_resume.run``'s td3_bc run, with the stale-checkpoint policy chosen."""
    cfg = TrainConfig(steps=60, batch_size=32, eta=0.5, eval_every=20, eval_episodes=3, last_evals=2, seed=seed)
    job = bandit_job(
        "td3_bc",
        cfg,
        learner_config=TINY_LEARNERS["td3_bc"],
        episode_returns=np.array([-3.0, -1.0]),
        checkpoints=[ckpt],
        restart_stale=restart_stale,
    )
    return train_offline(job)


def test_a_stale_checkpoint_is_set_aside_where_the_caller_owns_the_path(tmp_path, caplog):
    fresh, fresh_res = train_tiny("td3_bc", None, seed=3)
    ckpt = tmp_path / "c.pt"
    train_tiny("td3_bc", ckpt, stop_after=20, seed=99)  # another run's checkpoint at this path
    with pytest.raises(ValueError, match="another run"):
        retrain(ckpt, 3, restart_stale=False)
    with caplog.at_level(logging.WARNING, logger="cabi.checkpoint"):
        again, res = retrain(ckpt, 3, restart_stale=True)
    assert f"checkpoint {ckpt} belongs to another run: set aside as {ckpt}.stale" in warnings_of(caplog)
    assert res.resumed_from is None and res.evals == fresh_res.evals
    assert_bitwise_equal(fresh, again)
    assert load_checkpoint(ckpt)["run"]["train"]["seed"] == 3


def test_seeds_without_a_common_step_restart_together_when_asked(tmp_path, caplog):
    from cabi_core.training.job import train_offline_seeds

    full, _, _ = train_stacked(tmp_path / "full", seeds=[3, 4])
    _, _, paths = train_stacked(tmp_path / "part", stop_after=20, seeds=[3, 4])
    paths[1].unlink()  # seed 4 has nothing left: no step the two share
    with pytest.raises(ValueError, match="share no step"):
        train_stacked(tmp_path / "part", seeds=[3, 4])
    with caplog.at_level(logging.WARNING, logger="cabi.training"):
        again, res = train_offline_seeds(
            bandit_job("td3_bc", STACK_TRAIN, [3, 4], checkpoints=paths, restart_stale=True)
        )
    assert "share no step" in warnings_of(caplog) and res[0].resumed_from is None
    for i in range(2):
        assert max_gap(weights(again.member(i)), weights(full.member(i))) == 0.0


def test_checkpoints_carry_a_checksum_and_older_files_still_load(tmp_path):
    path = save_checkpoint({"step": 3, "w": torch.arange(5.0)}, tmp_path / "c.pt")
    data = path.read_bytes()
    assert data[-32 - len(MAGIC) : -32] == MAGIC
    assert torch.load(path, weights_only=True)["step"] == 3  # torch's own loader reads past the trailer
    path.write_bytes(data[: -32 - len(MAGIC)])  # a file from before the trailer existed
    assert load_checkpoint(path)["step"] == 3


def test_a_checkpoint_whose_networks_no_longer_fit_is_set_aside_and_training_starts_over(tmp_path, caplog):
    """The learner's code changed a network's shape without a new setting: the run's own
    checkpoint would fail ``load_state_dict`` on every rerun."""
    full, full_res = train_tiny("td3_bc", None)
    ckpt = tmp_path / "c.pt"
    train_tiny("td3_bc", ckpt, stop_after=40)
    state = load_checkpoint(ckpt)
    module = next(iter(state["learner"]["modules"]))
    key = next(k for k, v in state["learner"]["modules"][module].items() if v.ndim == 2)
    state["learner"]["modules"][module][key] = state["learner"]["modules"][module][key][:-1]
    save_checkpoint(state, ckpt)
    with caplog.at_level(logging.WARNING, logger="cabi.checkpoint"):
        again, res = train_tiny("td3_bc", ckpt)
    said = warnings_of(caplog)
    assert f"checkpoint {ckpt} does not fit the learner: modules.{module}.{key} is (" in said
    assert f"set aside as {ckpt}.misfit" in said
    assert res.resumed_from is None and res.evals == full_res.evals
    assert_bitwise_equal(full, again)


def test_stacked_seeds_start_over_together_when_one_checkpoint_does_not_fit(tmp_path, caplog):
    full, _, _ = train_stacked(tmp_path / "full")
    _, _, paths = train_stacked(tmp_path / "part", stop_after=40)
    state = load_checkpoint(paths[1])
    del state["learner"]["modules"][next(iter(state["learner"]["modules"]))]
    save_checkpoint(state, paths[1])
    with caplog.at_level(logging.WARNING, logger="cabi.checkpoint"):
        resumed, res, _ = train_stacked(tmp_path / "part")
    assert f"checkpoint {paths[1]} does not fit the learner: modules: missing" in warnings_of(caplog)
    assert all(r.resumed_from is None for r in res)
    for i in range(len(SEEDS)):
        assert max_gap(weights(resumed.member(i)), weights(full.member(i))) == 0.0
