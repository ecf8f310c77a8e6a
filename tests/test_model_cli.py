"""Command lines generated from the jobs' models: every field has its flag, and what a command line
gives is the job the flow receives."""

from __future__ import annotations

import argparse

import pytest
from pydantic import BaseModel, ValidationError

from flows import single, train
from flows.grid import cli as grid_cli
from flows.grid.parameters import GridParams
from flows.model_cli import given_fields


def _dests(parser: argparse.ArgumentParser) -> set[str]:
    return {action.dest for action in parser._actions}


@pytest.mark.parametrize(
    "model, parser",
    [
        (train.TrainJob, train.build_parser()),
        (single.CellJob, single.build_parser()),
        (GridParams, grid_cli.build_parser()),
    ],
)
def test_every_field_has_a_flag(model: type[BaseModel], parser: argparse.ArgumentParser) -> None:
    assert set(model.model_fields) <= _dests(parser)


def test_a_train_command_line_is_the_job() -> None:
    argv = [
        "--task", "hopper-medium", "--base", "iql", "--seed", "0", "3",
        "--preset", "mujoco", "--set", "expectile=0.8", "--set", "beta=2",
        "--steps", "500", "--no-progress", "--layout", "single",
    ]  # fmt: skip
    job = train.TrainJob(**given_fields(train.build_parser().parse_args(argv), train.TrainJob, train.MAPPING_FLAGS))
    assert job.seed == [0, 3] and job.base == "iql" and job.steps == 500
    assert job.learner_preset == "mujoco" and job.learner_overrides == {"expectile": 0.8, "beta": 2}
    assert job.progress is False and job.layout == "single"
    assert job.eval_every == train.TrainJob.model_fields["eval_every"].default  # not given: the model's default
    request = job.request()
    assert type(request) is train.TrainRequest and request.steps == 500 and not hasattr(request, "layout")


def test_a_train_flow_takes_one_seed_as_a_list() -> None:
    assert train.TrainJob(task="hopper-medium", base="td3_bc", seed=4).seed == [4]


def test_a_missing_required_field_is_the_models_one_line() -> None:
    args = train.build_parser().parse_args(["--base", "td3_bc", "--seed", "0"])
    with pytest.raises(ValidationError, match="task"):
        train.TrainJob(**given_fields(args, train.TrainJob, train.MAPPING_FLAGS))


def test_a_cell_command_line_is_the_job() -> None:
    argv = ["--task", "door-human", "--seed", "2", "--method", "bomi", "--set", "train.steps=100", "--record-episode"]
    args = single.build_parser().parse_args(argv)
    job = single.CellJob(**given_fields(args, single.CellJob, single.MAPPING_FLAGS))
    assert job.record_episode and job.device == "auto" and job.root is None
    cfg = job.resolve()
    assert (cfg.task, cfg.seed, cfg.method, cfg.train.steps) == ("door-human", 2, "bomi", 100)
    assert job.request().resolve() == cfg
