"""The grid's progress line: cells done / total and an ETA, from the --plan rates when they are
already measured, else from the wall time per cell the grid has finished (no server needed)."""

from __future__ import annotations

import json

from cabi_core.pipeline.layout import cell_id
from flows.grid import GridParams, GridProgress
from flows.grid.pricing import Rates, cached_unit_seconds, rates_key

RATES = Rates(ensemble_steps=100.0, cvae_steps=100.0, imagination_step_s=0.01, learner_updates=100.0, env_steps=1000.0)


def three_units():
    return GridParams(datasets=["hopper-medium"], seeds=[0, 1, 2], preset="quick").units()


def test_eta_from_plan_rates_counts_the_units_left_on_the_slots():
    units = three_units()
    progress = GridProgress(units, parallelism=2, key=None, planned=[100.0, 200.0, 300.0], already=set())
    assert progress.describe() == "0 / 3 cells done, ETA 5.0 min (--plan rates)"  # 300 s ‖ 200 + 100 s
    progress.record([cell_id(units[2][0])])
    assert progress.describe() == "1 / 3 cells done, ETA 3.3 min (--plan rates)"  # 200 s ‖ 100 s
    progress.record([cell_id(units[0][0])], failed=True)
    assert progress.describe() == "2 / 3 cells done, 1 failed, ETA 3.3 min (--plan rates)"


def test_a_unit_in_flight_is_owed_its_plan_less_the_time_it_has_run(monkeypatch):
    """The last units' ETA falls as they run, rather than standing at their whole price."""
    clock = [1000.0]
    monkeypatch.setattr("flows.grid.progress.time.monotonic", lambda: clock[0])
    units = three_units()
    ids = [cell_id(u[0]) for u in units]
    progress = GridProgress(units, parallelism=2, key=None, planned=[100.0, 200.0, 300.0], already=set())
    progress.began([ids[0]])
    progress.began([ids[1]])
    clock[0] += 60.0
    # 40 s and 140 s owed on the two slots; the 300 s unit waits for the first: 40 + 300 s
    assert progress.eta() == "5.7 min (--plan rates)"
    progress.record([ids[0]])
    progress.began([ids[2]])
    clock[0] += 100.0
    assert progress.eta() == "3.3 min (--plan rates)"  # 200 s of 300 s owed; 40 s of 200 s on the other
    progress.began([ids[2]])  # a retry keeps its first start
    clock[0] += 100.0
    assert progress.eta() == "1.7 min (--plan rates, 1 unit past its plan)"  # 100 s
    clock[0] += 200.0
    assert progress.eta() == "0 s (--plan rates, 2 units past their plan)"
    progress.record([ids[1], ids[2]])
    assert progress.eta() == "0 s"


def test_eta_from_elapsed_time_leaves_out_cells_found_in_the_store():
    units = three_units()
    ids = [cell_id(u[0]) for u in units]
    progress = GridProgress(units, parallelism=1, key=None, planned=None, already={ids[0]})
    progress.record([ids[0]])  # cached: finishes at once, says nothing about the others' time
    assert progress.eta() == "after the first cell"
    progress.t0 -= 60.0
    progress.record([ids[1]])
    assert progress.describe().startswith("2 / 3 cells done, ETA 6") and progress.eta().endswith(" s")


def test_plan_seconds_come_only_from_rates_already_measured(tmp_path):
    units = three_units()
    cache = tmp_path / "rates.json"
    assert cached_unit_seconds(units, cache) is None  # nothing measured: no estimate, no calibration
    cache.write_text(json.dumps({rates_key(units[0][0]): RATES.to_dict()}))
    seconds = cached_unit_seconds(units, cache)
    assert seconds is not None and len(seconds) == 3 and seconds[0] == seconds[1] > 0
    done = {cell_id(units[1][0])}
    assert cached_unit_seconds(units, cache, done=done)[1] == 0.0


def test_an_inline_grid_starts_each_units_clock_as_a_thread_takes_it_up(monkeypatch):
    """Inline, the clock starts when a thread takes the unit up, and a unit that fails has one too."""
    from flows.grid import dispatch
    from flows.grid.progress import Outcome

    units = three_units()
    ids = [cell_id(u[0]) for u in units]

    def fake_cell_flow(cell, **_):
        if cell_id(cell) == ids[1]:
            raise RuntimeError("this cell fails")
        return {"cell_id": cell_id(cell), "label": cell.label, "score": 1.0, "last_mean_score": 1.0}

    monkeypatch.setattr(dispatch, "cell_flow", fake_cell_flow)
    progress = GridProgress(units, parallelism=1, key=None, planned=[1.0, 2.0, 3.0], already=set())
    outcome = Outcome(progress=progress)
    params = GridParams(datasets=["hopper-medium"], seeds=[0, 1, 2], preset="quick", cell_retries=0)
    dispatch.inline_all(units, "unused-root", params, 1, outcome)
    assert sorted(progress.started) == [0, 1, 2]
    assert progress.started[0] <= progress.started[1] <= progress.started[2]  # one thread, in order
    assert progress.finished == set(ids) and progress.failed == 1
