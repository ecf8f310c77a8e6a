"""The ``--plan`` estimator: budgets in each stage's own units, priced with rates measured by
running the real stage code briefly, and the grid's wall time on k cells at a time."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from cabi_core.pipeline.config import CellRequest
from cabi_core.pipeline.layout import cell_id
from flows.grid.pricing import Rates, dataset_rows, makespan, measured_rates, plan, stage_seconds

DOOR = Path(__file__).resolve().parents[2] / "shared" / "data" / "d4rl"


def test_stage_budgets_follow_the_config():
    cfg = CellRequest(task="hopper-medium", seed=0).resolve()
    rates = Rates(
        ensemble_steps=10.0, cvae_steps=100.0, imagination_step_s=5.0, learner_updates=200.0, env_steps=5000.0
    )
    s = stage_seconds(cfg, 1_000_000, rates)
    steps_per_epoch = math.ceil((1_000_000 - 1000) / 256)  # hold-out: min(20 % + 1, 1000)
    assert s["fit-dynamics-forward"] == pytest.approx(100 * steps_per_epoch / 10.0)
    assert s["fit-dynamics-backward"] == s["fit-dynamics-forward"]
    assert s["fit-cvae-backward"] == pytest.approx(cfg.cvae.max_steps / 100.0)
    # the FIFO keeps 2M samples; each round yields 2 directions x H x 12 000 kept rows
    rounds = cfg.imagination.effective_rounds()
    assert rounds < cfg.imagination.rounds
    assert s["imagine"] == pytest.approx(rounds * (3 + 3) * 5.0)  # horizons 3 + 3 (Table 7, hopper-medium)
    evals = 1_000_000 // 5000
    assert s["train-agent"] == pytest.approx(1_000_000 / 200.0 + evals * 10 * 1000 / 5000.0)
    plain = stage_seconds(CellRequest(task="hopper-medium", method="none").resolve(), 1_000_000, rates)
    assert set(plain) == {"train-agent", "evaluate"}


def test_makespan_packs_longest_first():
    assert makespan([], 2) == 0.0
    assert makespan([4, 3, 3, 2], 2) == 6.0
    assert makespan([5, 1, 1], 4) == 5.0
    assert makespan([1.0] * 10, 1) == 10.0
    assert makespan([], 2, busy=[3.0]) == 3.0  # a job running alone
    assert makespan([4.0], 2, busy=[1.0, 2.0]) == 5.0  # waits for the first worker to free
    assert makespan([4.0, 1.0], 1, busy=[2.0, 2.0]) == 6.0  # more running than slots: each holds one


def test_dataset_rows_from_the_file_or_the_published_size(tmp_path, monkeypatch):
    rows, source = dataset_rows("door-human", str(DOOR))
    assert rows == 6729 and source.startswith("file")
    for var in ("CABI_DATASET_DIR", "D4RL_DATASET_DIR"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("CABI_REBUILT_DIR", str(tmp_path / "rebuilt"))
    monkeypatch.setenv("CABI_DOWNLOAD", "0")
    assert dataset_rows("hopper-medium-replay") == (200_918, "D4RL size")
    # a rebuilt copy where a cell would find it is what the plan prices
    from cabi_core.datasets.rebuilding.recipes import rebuild

    rebuild("hopper-random", steps=1500, out=tmp_path / "rebuilt")
    rows, source = dataset_rows("hopper-random")
    assert rows == 1500 and "rebuilt" in source
    assert dataset_rows("riskworld-random")[1] == "generated"
    (tmp_path / "rebuilt" / "hopper-medium.hdf5").write_bytes(b"not an HDF5 file")  # found, but unreadable
    rows, source = dataset_rows("hopper-medium")
    assert rows == 1_000_000 and source.startswith("D4RL size (no row count in ") and source.endswith(".hdf5)")


def test_plan_measures_rates_once_and_caches_them(tmp_path):
    cells = [CellRequest(task="riskworld-random", seed=s, preset="quick").resolve() for s in (0, 1)]
    cache = tmp_path / "rates.json"
    lines: list[str] = []
    first = plan(cells, parallelism=2, cache=cache, log=lines.append)
    assert len(lines) == 1 and "measuring" in lines[0]  # the two seeds share one measurement
    stored = json.loads(cache.read_text())
    assert len(stored) == 1
    rate = next(iter(stored.values()))
    load = rate.pop("load_per_core")  # the machine's, not a rate: an idle machine measures 0
    assert load is None or load >= 0
    assert all(v > 0 for v in rate.values() if v is not None)
    again = plan(cells, parallelism=1, cache=cache, log=lines.append)
    assert len(lines) == 1  # cached: nothing measured
    assert again["wall_seconds"] == pytest.approx(2 * first["wall_seconds"])
    done = plan(cells, parallelism=2, cache=cache, done={cell_id(cells[0])}, log=lines.append)
    assert done["cpu_seconds"] == pytest.approx(first["cpu_seconds"] / 2)
    assert measured_rates(cells, cache).keys() == first["rates"].keys()


def test_cells_that_share_a_seeds_models_pay_for_fitting_them_once(tmp_path):
    """k values (and η) of one seed reuse its committed models and its rollout: only the first cell
    is priced for fitting them and for rolling out, at the rounds the smallest k keeps; another
    seed, or a method whose chain orders the directions otherwise, pays."""
    cells = [
        CellRequest(task="riskworld-random", seed=seed, preset="quick", k=k).resolve()
        for seed, k in ((0, 20), (0, 100), (1, 20))
    ] + [CellRequest(task="riskworld-random", seed=0, preset="quick", method="reverse").resolve()]
    out = plan(cells, parallelism=1, cache=tmp_path / "rates.json", log=lambda _: None)
    fits = [sum(v for k, v in e.stages.items() if k.startswith("fit-")) for e in out["cells"]]
    assert fits[0] > 0 and fits[1] == 0 and fits[2] == pytest.approx(fits[0])
    assert fits[3] > 0  # reverse fits its backward model as the chain's first direction: another seed
    imagine = [e.stages["imagine"] for e in out["cells"]]
    assert imagine[1] == 0 and imagine[0] == pytest.approx(imagine[2]) and imagine[3] > 0
    assert cells[0].imagination.effective_rounds() > cells[1].imagination.effective_rounds()
    # the k = 100 cell first: it rolls out for the k = 20 one too, so it is priced at k = 20's rounds
    swapped = plan([cells[1], cells[0]], parallelism=1, cache=tmp_path / "rates.json", log=lambda _: None)
    assert [e.stages["imagine"] for e in swapped["cells"]] == [pytest.approx(imagine[0]), 0]
    # the k = 20 buffer already in the store: the k = 100 cell rolls out alone, for its own rounds
    held = plan(
        cells,
        parallelism=1,
        cache=tmp_path / "rates.json",
        log=lambda _: None,
        progress={cell_id(cells[0]): {"imagine": 1.0}},
    )
    k20, k100 = (e.stages["imagine"] for e in held["cells"][:2])
    rounds = [c.imagination.effective_rounds() for c in cells[:2]]
    assert k20 == 0 and k100 == pytest.approx(imagine[0] * rounds[1] / rounds[0])


def test_a_plan_takes_off_the_share_of_a_stage_its_checkpoint_holds(tmp_path):
    """A learner checkpointed at 40 % of its updates costs 60 % of its training; an ensemble fit
    a quarter done, three quarters, once for the cells that share it; the other stages in full."""
    cells = [CellRequest(task="riskworld-random", seed=0, preset="quick", k=k).resolve() for k in (20, 100)]
    cache = tmp_path / "rates.json"
    full = plan(cells, parallelism=1, cache=cache, log=lambda _: None)["cells"]
    # as the store reports them: a shared fit's checkpoint and commit are every sharing cell's
    models = {"fit-dynamics-forward": 0.25, "fit-cvae-forward": 1.0}
    shares = {cell_id(cells[0]): {"train-agent": 0.4, **models}, cell_id(cells[1]): models}
    part = plan(cells, parallelism=1, cache=cache, log=lambda _: None, progress=shares)["cells"]
    assert part[0].stages["train-agent"] == pytest.approx(0.6 * full[0].stages["train-agent"])
    assert part[0].stages["fit-dynamics-forward"] == pytest.approx(0.75 * full[0].stages["fit-dynamics-forward"])
    assert part[0].stages["fit-cvae-forward"] == 0 and part[0].committed == {"fit-cvae-forward"}
    assert part[0].stages["fit-dynamics-backward"] == pytest.approx(full[0].stages["fit-dynamics-backward"])
    assert part[1].stages == full[1].stages  # the k = 100 cell: its own learner, the shared fits priced once
    assert part[1].committed == {"fit-cvae-forward"} and part[1].progress["fit-dynamics-forward"] == 0.25
    assert part[0].seconds < full[0].seconds


def test_grid_plan_cli_runs_without_a_server_and_writes_nothing_under_its_root(tmp_path, capsys, monkeypatch):
    from flows.grid import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    root = tmp_path / "root"
    args = ["--plan", "--datasets", "riskworld-random", "--seeds", "0", "--preset", "quick", "--root", str(root)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "riskworld-random/td3_bc/cabi/seed0" in out and "to run" in out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["cells"] == 1 and summary["wall_seconds"] > 0
    cache = tmp_path / "cache" / "cabi" / "estimates" / "rates.json"
    assert cache.exists() and f"kept in {cache}" in out
    assert not root.exists()  # a dry run: the root is neither created nor written


def test_a_plan_says_when_its_rates_were_measured_on_a_busy_machine_and_remeasures_them(tmp_path, capsys, monkeypatch):
    from flows.grid import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    args = ["--plan", "--datasets", "riskworld-random", "--seeds", "0", "--preset", "quick", "--root", str(tmp_path)]
    assert main(args) == 0
    cache = tmp_path / "cache" / "cabi" / "estimates" / "rates.json"
    known = json.loads(cache.read_text())
    (key,) = [k for k in known if not k.startswith("startup:")]
    assert isinstance(known[key]["load_per_core"], float)  # the load as it was measured
    known[key]["load_per_core"] = 3.0  # as if measured beside three cores' worth of other work
    cache.write_text(json.dumps(known))
    capsys.readouterr()
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "1 of the 1 rate measurements" in out and "load up to 3.0 per core" in out and "--remeasure" in out
    assert main([*args, "--remeasure"]) == 0
    assert "measuring stage rates" in capsys.readouterr().out
    assert json.loads(cache.read_text())[key]["load_per_core"] != 3.0  # measured again, in place
    assert main(["--remeasure"]) == 2 and "goes with --plan" in capsys.readouterr().err


def test_grid_cli_starts_from_a_deployment_and_takes_per_dataset_learners(tmp_path, capsys):
    from flows.grid import main

    # the smoke deployment's datasets, narrowed by a flag; a dataset's own learner
    assert (
        main(
            [
                "--plan",
                "--deployment",
                "smoke",
                "--datasets",
                "riskworld-random",
                "--learner",
                "riskworld-random=iql",
                "--root",
                str(tmp_path),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "riskworld-random/iql/cabi/seed0" in out and "door-human" not in out
    assert main(["--plan", "--deployment", "smoke", "--learner", "door-human", "--root", str(tmp_path)]) == 2
    assert "DATASET=BASE" in capsys.readouterr().err


def test_a_stacked_unit_is_priced_with_the_stacked_rate_and_scheduled_as_one_job(tmp_path):
    from flows.grid import GridParams

    params = GridParams(datasets=["riskworld-random"], seeds=[0, 1, 2], preset="quick", seed_layout="stacked")
    units = params.units()
    assert [len(u) for u in units] == [3]
    out = plan(params.cells(), parallelism=3, cache=tmp_path / "rates.json", units=units, log=lambda _: None)
    (rate,) = out["rates"].values()
    assert rate["stack"] == 3 and rate["stacked_seed_updates"] > 0
    from cabi_core.datasets.registry import get_spec

    t, horizon = params.cells()[0].train, get_spec("riskworld-random").horizon
    evals = math.ceil(t.steps / t.eval_every) * t.eval_episodes * horizon / rate["env_steps"]
    for estimate in out["cells"]:
        assert estimate.stages["train-agent"] == pytest.approx(t.steps / rate["stacked_seed_updates"] + evals)
    assert out["wall_seconds"] == pytest.approx(out["cpu_seconds"])  # one job, even with 3 slots


def test_runs_on_the_servers_machine_share_its_cores_with_the_orchestration():
    from flows.grid.pricing import makespan, shared_machine_wall

    jobs = [100.0, 100.0, 100.0, 100.0]
    # two runs on four cores: each keeps a whole core, the server fits beside them
    assert shared_machine_wall(jobs, 2, cores=4, orchestration=0.5) == makespan(jobs, 2) == 200.0
    # two runs on two cores beside a server taking 0.2 of one: each gets 0.9 of a core
    assert shared_machine_wall(jobs, 2, cores=2, orchestration=0.2) == pytest.approx(200.0 / 0.9)
    # more runs than cores: they share what is left
    assert shared_machine_wall(jobs, 4, cores=2, orchestration=0.0) == pytest.approx(200.0)


def test_a_dataset_with_no_file_is_named_beside_the_price():
    """Priced at D4RL's size for want of a file: the plan says so, once per dataset, and not for
    a file it read, a generated set or a cell already done."""
    from flows.grid.pricing import PUBLISHED_SIZE, CellEstimate, unfound_data

    cells = [
        CellEstimate("halfcheetah-random/td3_bc/cabi/seed0", 1_000_000, PUBLISHED_SIZE, {}, task="halfcheetah-random"),
        CellEstimate("halfcheetah-random/td3_bc/cabi/seed1", 1_000_000, PUBLISHED_SIZE, {}, task="halfcheetah-random"),
        CellEstimate("hopper-random/td3_bc/cabi/seed0", 1_000_000, PUBLISHED_SIZE, {}, done=True, task="hopper-random"),
        CellEstimate("door-human/iql/cabi/seed0", 6729, "file door.hdf5", {}, task="door-human"),
        CellEstimate("riskworld-random/td3_bc/cabi/seed0", 10_000, "generated", {}, task="riskworld-random"),
    ]
    lines = unfound_data(cells)
    assert len(lines) == 1 and lines[0].startswith("halfcheetah-random: no data file on this machine")
    assert "1,000,000 rows" in lines[0] and "python -m flows.rebuild --task halfcheetah-random, then" in lines[0]
    # each recipe's own files; a human set cannot be rebuilt at all
    hints = {
        task: unfound_data([CellEstimate(task, 10, PUBLISHED_SIZE, {}, task=task)])[0]
        for task in ("hopper-medium", "walker2d-medium-expert", "pen-cloned", "door-human")
    }
    assert "--task hopper-medium --policy FILE, then" in hints["hopper-medium"]
    assert "--policy FILE --expert-policy FILE" in hints["walker2d-medium-expert"]
    assert "--task pen-cloned --human-file FILE" in hints["pen-cloned"]
    assert "door-human cannot be rebuilt" in hints["door-human"] and "flows.rebuild" not in hints["door-human"]


def test_the_load_a_measurement_records_is_other_processes_work():
    """A process spinning on one core shows in the share the plan reads; the plan's own sleep does not."""
    import os
    import subprocess
    import sys
    import time

    from flows.grid.pricing import others_load_per_core

    spinner = subprocess.Popen(
        [sys.executable, "-c", "import time\nend = time.time() + 30\nwhile time.time() < end: pass"]
    )
    try:
        time.sleep(0.5)  # let it start spinning
        busy = others_load_per_core()
    finally:
        spinner.kill()
        spinner.wait()
    assert busy is not None and 0.8 / (os.cpu_count() or 1) <= busy <= 1.0
