"""The grid's parameters are written once (GridParams): the flow's signature, the parameter
schema a deployment publishes and the command line are generated from it and cannot drift."""

from __future__ import annotations

import inspect

import pytest

from flows.grid import GridParams, grid_flow
from flows.grid.catalog import GRID_DEPLOYMENTS
from flows.grid.cli import MAPPING_FLAGS, build_parser, params_from_args


def test_the_flow_takes_every_field_as_its_own_parameter_with_the_fields_default():
    signature = inspect.signature(grid_flow.fn)
    assert list(signature.parameters) == list(GridParams.model_fields)
    defaults = GridParams().model_dump()
    assert {name: p.default for name, p in signature.parameters.items()} == defaults


def test_the_published_schema_carries_the_fields_bounds_and_choices():
    schema = grid_flow.parameters.model_dump()
    props = schema["properties"]
    assert list(props) == list(GridParams.model_fields) and not schema.get("required")
    assert props["seeds"]["items"]["minimum"] == 0 and props["seeds"]["minItems"] == 1
    assert "riskworld-random" in props["datasets"]["items"]["enum"]
    assert props["mode"]["enum"] == ["inline", "dispatch"]
    k = next(a for a in props["k"]["anyOf"] if a.get("type") == "array")["items"]
    assert (k["minimum"], k["maximum"]) == (0, 100)
    assert props["stuck_seconds"]["description"].startswith("dispatch:")


def test_prefect_refuses_a_bad_parameter_before_the_run_body():
    from prefect.exceptions import ParameterTypeError

    with pytest.raises(ParameterTypeError):
        grid_flow.validate_parameters({"seeds": [-1]})
    assert grid_flow.validate_parameters({"mode": "dispatch"})["mode"] == "dispatch"


@pytest.mark.parametrize(
    "params, needle",
    [
        ({"seeds": [2**63]}, "less than or equal to 2147483647"),
        ({"seeds": [1e20]}, "seeds.0"),
        ({"k": [float("nan")]}, "finite number"),
        ({"eta": [float("nan")]}, "finite number"),
    ],
)
def test_seeds_are_bounded_and_nan_is_no_number_in_the_grids_parameters(params, needle):
    from prefect.exceptions import ParameterTypeError

    with pytest.raises(ParameterTypeError, match=needle):
        grid_flow.validate_parameters(params)
    assert grid_flow.parameters.model_dump()["properties"]["seeds"]["items"]["maximum"] == 2**31 - 1


def test_every_field_has_a_flag_and_the_flags_give_the_same_params():
    parser = build_parser()
    dests = {a.dest for a in parser._actions}
    assert set(GridParams.model_fields) <= dests
    a = parser.parse_args(
        [
            "--datasets",
            "riskworld-random",
            "--seeds",
            "2",
            "3",
            "--methods",
            "cabi",
            "bomi",
            "--base",
            "td3_bc",
            "--k",
            "10",
            "20",
            "--cell-retries",
            "4",
            "--lost-seconds",
            "300",
            "--seed-layout",
            "stacked",
            "--learner",
            "riskworld-random=iql",
            "--set",
            "dynamics.epochs=3",
            "--set",
            "train.steps=300",
            "--set",
            "train.eta=0.5",
        ]
    )
    params = params_from_args(a)
    assert params == GridParams(
        datasets=["riskworld-random"],
        seeds=[2, 3],
        methods=["cabi", "bomi"],
        base="td3_bc",
        k=[10, 20],
        cell_retries=4,
        lost_seconds=300,
        seed_layout="stacked",
        learners={"riskworld-random": "iql"},
        overrides={"dynamics": {"epochs": 3}, "train": {"steps": 300, "eta": 0.5}},
    )
    assert all(c.dynamics.epochs == 3 and c.train.steps == 300 for c in params.cells())


def test_a_dataset_sweeps_its_own_k_values_and_the_others_the_grids():
    parser = build_parser()
    a = parser.parse_args(
        ["--datasets", "riskworld-random", "door-human", "--k", "0", "20", "--dataset-k", "riskworld-random=0,10,50"]
    )
    params = params_from_args(a)
    assert params.dataset_k == {"riskworld-random": [0.0, 10.0, 50.0]}
    ks = sorted({(c.task, c.imagination.keep_percent if c.imagination else None) for c in params.cells()})
    assert ks == [("door-human", 0.0), ("door-human", 20.0)] + [("riskworld-random", k) for k in (0.0, 10.0, 50.0)]
    with pytest.raises(ValueError, match="does not run: walker2d-random"):
        GridParams(datasets=["door-human"], dataset_k={"walker2d-random": [10]})


def test_a_dataset_takes_its_own_settings_over_the_grids():
    a = build_parser().parse_args(
        [
            "--datasets",
            "riskworld-random",
            "door-human",
            "--set",
            "dynamics.epochs=4",
            "--set",
            "train.steps=300",
            "--dataset-set",
            "door-human:dynamics.epochs=2",
        ]
    )
    params = params_from_args(a)
    epochs = {c.task: (c.dynamics.epochs, c.train.steps) for c in params.cells()}
    assert epochs == {"riskworld-random": (4, 300), "door-human": (2, 300)}
    with pytest.raises(ValueError, match="does not run: hopper-medium"):
        GridParams(datasets=["door-human"], dataset_overrides={"hopper-medium": {"dynamics": {"epochs": 1}}})


def test_set_adds_to_a_deployments_parameters_and_is_refused_like_flows_single(capsys):
    from flows.grid import main

    a = build_parser().parse_args(["--deployment", "smoke", "--set", "train.steps=10"])
    params = params_from_args(a)
    assert params.datasets == GRID_DEPLOYMENTS["smoke"][1]["datasets"] and params.overrides == {"train": {"steps": 10}}
    assert main(["--plan", "--set", "steps=10"]) == 2
    assert "SECTION.KEY" in capsys.readouterr().err
    assert set(MAPPING_FLAGS) == {n for n, f in GridParams.model_fields.items() if "dict" in str(f.annotation)}


def test_every_named_grid_validates():
    for _, params in GRID_DEPLOYMENTS.values():
        GridParams.model_validate(params)


def test_recording_is_a_grid_flag_and_refused_for_a_dataset_without_a_renderer():
    parser = build_parser()
    on = params_from_args(parser.parse_args(["--datasets", "door-human", "--record-episode"]))
    assert on.record_episode is True
    assert params_from_args(parser.parse_args(["--datasets", "door-human"])).record_episode is False
    with pytest.raises(ValueError, match="riskworld-random has no renderer"):
        GridParams(datasets=["riskworld-random"], record_episode=True)


def test_a_unit_imagines_with_the_filters_that_share_its_seeds_rollouts():
    from flows.grid.sharing import imagine_with

    params = GridParams(
        datasets=["riskworld-random"],
        seeds=[0, 1],
        methods=["cabi", "bomi", "forward"],
        k=[20, 50],
        preset="quick",
        seed_layout="stacked",
    )
    cells, units = params.cells(), params.units()
    by_name = {u[0].imagination.filter_name: u for u in units}
    assert set(by_name) == {"cabi k=20", "cabi k=50", "bomi", "forward"} and all(len(u) == 2 for u in units)
    shared = [im.filter_name for im in imagine_with(by_name["cabi k=20"], cells)]
    assert shared == ["bomi", "cabi k=50"]  # forward rolls out one direction: another rollout
    assert imagine_with(by_name["forward"], cells) == []
    # a filter only one of the unit's seeds has is not rolled out for: it would be work for no cell
    k50_seed0 = [c for c in cells if c.imagination.filter_name == "cabi k=50" and c.seed == 0]
    assert imagine_with(by_name["cabi k=20"], by_name["cabi k=20"] + k50_seed0) == []
    # nor one whose models differ
    longer = GridParams(
        datasets=["riskworld-random"], seeds=[0, 1], k=[50], preset="quick", overrides={"dynamics": {"epochs": 2}}
    ).cells()
    assert imagine_with(by_name["cabi k=20"], by_name["cabi k=20"] + longer) == []
