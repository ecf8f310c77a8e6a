"""How long a cell and a grid will take here: stage budgets × rates measured on this machine.

A cell's cost is fixed by its config and its dataset's size, so it can be priced before anything
runs. Each stage's budget is counted in the unit its code loops over — ensemble steps
(epochs × ⌈train rows / batch⌉), CVAE steps (the ``max_steps`` bound), imagination rounds (the
rounds the FIFO keeps; once for the cells that share a rollout, at the most rounds any of them
keeps), learner updates, and environment steps for the evaluations (every
episode at full length) — and priced with rates measured by running the real code briefly
(:func:`calibrate`: one ensemble epoch on synthetic rows of the task's shape, 30 CVAE steps, one
rollout step per direction at the configured rollout batch, 30 learner updates, 300 env steps
with the learner's policy). Early stopping and early episode ends only make a stage shorter, so the
estimate is an upper bound on work at the measured speed.

Rates are measured per (shape, stage config, threads, CPU) and cached in a JSON file, so a second
plan of the same grid is instant. Dataset sizes come from the file when it can be found, else
from D4RL's published sizes (``APPROX_ROWS``; human sets approximate).
"""

from __future__ import annotations

import functools
import heapq
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from cabi_core.agents import STACKED, make_learner, resolve_config
from cabi_core.datasets.locate import locate
from cabi_core.datasets.rebuilding.recipes import RebuildError, needed_inputs
from cabi_core.datasets.registry import get_spec
from cabi_core.hardware import detect
from cabi_core.imagination import ImaginationModels, imagine, rollout_signature
from cabi_core.models.cvae import fit_rollout_policy
from cabi_core.models.dynamics import fit_dynamics, holdout_size
from cabi_core.pipeline.config import CellConfig
from cabi_core.pipeline.layout import cell_id, digest
from cabi_core.training.mixing import MixedSampler
from cabi_core.transitions import Transitions
from flows.grid.sharing import rollout_key
from flows.rebuild import input_flag

# Transitions after D4RL's qlearning_dataset step (v0 files; timeout rows and the last row dropped);
# human sets: demo rows.
APPROX_ROWS: dict[str, int] = {
    "halfcheetah-medium-replay": 100_899,
    "hopper-medium-replay": 200_918,
    "walker2d-medium-replay": 100_929,
    "hopper-medium-expert": 1_199_953,
    "halfcheetah-medium-expert": 2_000_000,
    "walker2d-medium-expert": 2_000_000,
    "pen-human": 5_000,
    "door-human": 6_703,
    "hammer-human": 11_000,
    "relocate-human": 10_000,
    "pen-cloned": 500_000,
    "pen-expert": 500_000,
}
DEFAULT_ROWS = 1_000_000
# Above this load per core (the cores other processes keep busy as measuring starts) the rates
# are the speed of a shared machine: on a 2-core AMD EPYC, a calibration beside two running units of
# five stacked TD3_BC seeds measured their stacked rate at under 40 % of what they trained at.
BUSY_LOAD_PER_CORE = 0.5
PUBLISHED_SIZE = "D4RL size"  # where dataset_rows found no file


@dataclass(frozen=True)
class Rates:
    """Measured speeds of one cell configuration's stages (per second, one process)."""

    ensemble_steps: float
    cvae_steps: float
    imagination_step_s: float  # seconds per rollout step of one direction (rollout_batch start states)
    learner_updates: float
    env_steps: float  # environment steps with the learner's policy acting
    stacked_seed_updates: float | None = None  # seed-updates/s with ``stack`` seeds trained together
    stack: int = 1
    load_per_core: float | None = None  # share of the cores other processes kept busy as measuring began

    @property
    def busy(self) -> bool:
        """Measured while other work held the cores: every price from them is too high."""
        return self.load_per_core is not None and self.load_per_core > BUSY_LOAD_PER_CORE

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass
class CellEstimate:
    label: str
    rows: int
    rows_source: str
    stages: dict[str, float]  # stage → seconds (0 for a stage the store already holds)
    done: bool = False
    task: str = ""
    progress: Mapping[str, float] = field(default_factory=dict)  # stage → share the store holds (1: committed)

    @property
    def committed(self) -> set[str]:
        return {stage for stage, share in self.progress.items() if share >= 1.0}

    @property
    def seconds(self) -> float:
        return 0.0 if self.done else sum(self.stages.values())


def dataset_rows(task: str, dataset_dir: str | None = None) -> tuple[int, str]:
    """(transitions, where the number comes from) without loading the data."""
    spec = get_spec(task)
    if spec.domain == "toy":
        return 10_000, "generated"
    published = APPROX_ROWS.get(spec.name, DEFAULT_ROWS)
    try:  # the file a cell would read (a folder, $CABI_DATASET_DIR, a rebuilt copy, …), never a download
        path = locate(spec, dataset_dir=dataset_dir, download=False, progress=False).path
    except Exception:  # not on this machine
        return published, PUBLISHED_SIZE
    try:
        with h5py.File(path, "r") as f:
            if "rewards" in f:
                return int(f["rewards"].shape[0]), f"file {path}"
    except Exception:  # a file it cannot read is priced at the published size, and says so
        pass
    return published, f"{PUBLISHED_SIZE} (no row count in {path})"


def unfound_data(cells: list[CellEstimate]) -> list[str]:
    """A line per dataset priced at D4RL's published size because no file of it is on this
    machine: its cells stop at import-dataset unless they may download it, and a rebuilt set's
    size is what its ``--steps`` made it, so the price may be far off (10⁶ rows priced for a
    rebuilt 10⁵ prices its models 10× too high)."""
    found = {e.task: e.rows for e in cells if e.rows_source == PUBLISHED_SIZE and not e.done}
    return [
        f"{task}: no data file on this machine, priced at D4RL's size ({rows:,} rows); its cells stop at "
        f"import-dataset unless they may download it. {_offline_hint(task)}"
        for task, rows in sorted(found.items())
    ]


def _offline_hint(task: str) -> str:
    """How to make the dataset here without a download: its rebuild command with the files its
    recipe needs, or why it cannot be rebuilt."""
    try:
        inputs = needed_inputs(task)
    except RebuildError as err:
        return f"Offline: {err}"
    files = "".join(f" {input_flag(name)} FILE" for name, _ in inputs)
    return f"Offline: python -m flows.rebuild --task {task}{files}, then price again"


def stage_seconds(
    cfg: CellConfig, rows: int, rates: Rates, stacked: bool = False, imagine_rounds: int | None = None
) -> dict[str, float]:
    """Each stage's budget divided by its measured rate; ``stacked``: this cell's share of a
    stacked-seed training (its updates at the stack's seed-updates/s); ``imagine_rounds``: the
    rounds its rollout runs when it serves other cells too (default: its own FIFO's)."""
    spec = get_spec(cfg.task)
    out: dict[str, float] = {}
    if cfg.imagination is not None:
        im = cfg.imagination
        steps = cfg.dynamics.epochs * math.ceil((rows - holdout_size(rows, cfg.dynamics)) / cfg.dynamics.batch_size)
        for d in im.model_directions:
            out[f"fit-dynamics-{d}"] = steps / rates.ensemble_steps
            out[f"fit-cvae-{d}"] = cfg.cvae.max_steps / rates.cvae_steps
        steps_per_round = sum(
            {"forward": im.forward_horizon, "backward": im.backward_horizon}[d] for d in im.directions
        )
        rounds = im.effective_rounds() if imagine_rounds is None else imagine_rounds
        out["imagine"] = rounds * steps_per_round * rates.imagination_step_s
    t = cfg.train
    evals = math.ceil(t.steps / t.eval_every)
    updates = rates.stacked_seed_updates if stacked and rates.stacked_seed_updates else rates.learner_updates
    out["train-agent"] = t.steps / updates + evals * t.eval_episodes * spec.horizon / rates.env_steps
    out["evaluate"] = t.final_eval_episodes * spec.horizon / rates.env_steps
    return out


def _synthetic(obs_dim: int, act_dim: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    nxt = (obs + 0.1 * rng.standard_normal((n, obs_dim))).astype(np.float32)
    return Transitions(obs, act, rng.standard_normal(n).astype(np.float32), nxt, np.zeros(n, np.float32))


def calibrate(cfg: CellConfig, stack: int = 1, precision: str = "fp32") -> Rates:
    """Run each stage's real code for a moment on synthetic rows of the task's shape (and, for
    ``stack`` > 1, ``stack`` seeds' learners trained together in ``precision``)."""
    # why: gymnasium and MuJoCo only when rates are calibrated, not for a --plan from cached rates
    from cabi_core.envs import make_env

    load = others_load_per_core()
    spec = get_spec(cfg.task)
    o, a = spec.obs_dim, spec.act_dim
    dyn = cfg.dynamics.model_copy(update={"epochs": 1, "early_stop_patience": None})
    data = _synthetic(o, a, 30 * dyn.batch_size + 200)
    ens_rate = cvae_rate = step_s = float("nan")
    if cfg.imagination is not None:
        fwd, report = fit_dynamics(data, "forward", dyn, seed=0)
        ens_rate = report.samples_per_second / (dyn.ensemble_size * dyn.batch_size)
        bwd, _ = fit_dynamics(data, "backward", dyn, seed=1)
        cv = cfg.cvae.model_copy(update={"max_steps": 30, "eval_every": 30, "patience": None})
        t0 = time.perf_counter()
        pf, _ = fit_rollout_policy(data, "forward", 1.0, cv, seed=0)
        cvae_rate = 30 / (time.perf_counter() - t0)
        pb, _ = fit_rollout_policy(data, "backward", 1.0, cv, seed=1)
        im = _one_step(cfg.imagination)
        t0 = time.perf_counter()
        imagine(data, ImaginationModels(fwd, bwd, pf, pb), im, seed=0)
        step_s = (time.perf_counter() - t0) / len(im.directions)
    (learner,), (sampler,) = probe_learners(cfg, data, 1)
    learner.update(sampler.sample())
    t0 = time.perf_counter()
    for _ in range(30):
        learner.update(sampler.sample())
    upd_rate = 30 / (time.perf_counter() - t0)
    stacked = _stacked_rate(cfg, data, stack, precision) if stack > 1 else None
    env = make_env(spec.name, seed=0)
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(300):
        obs, _, term, trunc, _ = env.step(learner.act(obs))
        if term or trunc:
            obs, _ = env.reset()
    env_rate = 300 / (time.perf_counter() - t0)
    env.close()
    return Rates(ens_rate, cvae_rate, step_s, upd_rate, env_rate, stacked, stack, load)


def others_load_per_core(window: float = 1.0) -> float | None:
    """The share of the cores that other processes keep busy, sampled over ``window`` seconds
    while this one sleeps (Linux ``/proc/stat``; None where it cannot be read). Not the load
    average: a plan that has just measured one cell's rates would read its own work in that."""
    try:
        before = _busy_ticks()
        time.sleep(window)
        after = _busy_ticks()
    except (OSError, ValueError, IndexError):
        return None
    share = (after - before) / os.sysconf("SC_CLK_TCK") / window / (os.cpu_count() or 1)
    return round(min(share, 1.0), 2)  # ticks counted across the window's edges can add a hundredth


def _busy_ticks() -> int:
    """Clock ticks all cores spent busy (user, nice, system, irq, softirq, steal) since boot."""
    with open("/proc/stat") as f:
        user, nice, system, _idle, _iowait, irq, softirq, steal = (int(v) for v in f.readline().split()[1:9])
    return user + nice + system + irq + softirq + steal


def probe_learners(cfg: CellConfig, data: Any, n: int) -> tuple[list[Any], list[Any]]:
    """``n`` of the cell's learners (seeds 0..n-1), prepared on ``data``, each with an η-mixed
    sampler over it: what a rate or work probe of the learner stage runs."""
    lcfg = resolve_config(cfg.base, cfg.train.learner_preset, **cfg.train.learner_overrides)
    learners = [make_learner(cfg.base, data.obs_dim, data.act_dim, lcfg, seed=i) for i in range(n)]
    for learner in learners:
        learner.prepare(data, episode_returns=np.array([0.0, 1.0]))
    samplers = [MixedSampler(data, data, eta=cfg.train.eta, batch_size=cfg.train.batch_size, seed=i) for i in range(n)]
    return learners, samplers


def _stacked_rate(cfg: CellConfig, data: Any, stack: int, precision: str) -> float:
    """Seed-updates/s of ``stack`` seeds trained as one computation (``cabi_core.agents.stacked``)."""
    learners, samplers = probe_learners(cfg, data, stack)
    gens = [torch.Generator().manual_seed(i) for i in range(stack)]
    stacked = STACKED[cfg.base](learners, gens, precision=precision)
    stacked.update([s.sample() for s in samplers])
    t0 = time.perf_counter()
    for _ in range(20):
        stacked.update([s.sample() for s in samplers])
    return 20 * stack / (time.perf_counter() - t0)


def _one_step(im):
    """One round of one step per direction: what a rollout step costs, whatever the horizons."""
    return im.model_copy(update={"rounds": 1, "capacity": 10**9, "forward_horizon": 1, "backward_horizon": 1})


def rates_key(cfg: CellConfig, stack: int = 1, precision: str = "fp32") -> str:
    """Cells with equal keys run at equal speed: shape, stage configs, threads, CPU, seed stack."""
    spec = get_spec(cfg.task)
    hw = detect()
    parts = {
        "obs": spec.obs_dim,
        "act": spec.act_dim,
        "env": spec.env_id or spec.name,
        "base": cfg.base,
        "dynamics": cfg.dynamics,
        "cvae": cfg.cvae,
        "train": cfg.train.model_dump(exclude={"steps"}),
        # a rollout step costs what its rollout does, whatever its filter keeps: a k sweep measures once
        "imagination": rollout_signature(_one_step(cfg.imagination)) if cfg.imagination else None,
        "threads": torch.get_num_threads(),
        "cpu": hw.cpu,
        "bf16": hw.bf16,
    }
    if stack > 1:
        parts.update(stack=stack, stack_precision=precision)
    return digest(parts)


def measured_rates(
    cells: Iterable[CellConfig | tuple[CellConfig, int]],
    cache: str | Path | None = None,
    log=print,
    precision: str = "fp32",
    remeasure: bool = False,
) -> dict[str, Rates]:
    """Rates per :func:`rates_key`, measured once and kept in ``cache`` (a JSON file); with
    ``remeasure``, measured again over what the cache holds (rates taken on a busy machine). An
    item ``(cell, S)`` asks for the rates of S such cells' seeds trained together."""
    path = Path(cache) if cache else None
    known: dict[str, dict] = json.loads(path.read_text()) if path and path.exists() else {}
    out: dict[str, Rates] = {}
    for item in cells:
        cfg, stack = item if isinstance(item, tuple) else (item, 1)
        key = rates_key(cfg, stack, precision)
        if key in out:
            continue
        if key not in known or remeasure:
            extra = f", {stack} seeds stacked in {precision}" if stack > 1 else ""
            log(f"measuring stage rates for {cfg.task} ({cfg.base}, {cfg.preset}{extra}) …")
            known[key] = calibrate(cfg, stack, precision).to_dict()
            if path:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(known, indent=1))
        out[key] = Rates(**known[key])
    return out


def rates_cache() -> Path:
    """Where measured rates are kept: ``$XDG_CACHE_HOME/cabi/estimates/rates.json`` (default
    ``~/.cache``). Rates describe this machine (each is keyed by its CPU, threads and the cell's
    shapes), not a store, so one file serves every root and a plan writes nothing under its root."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "cabi" / "estimates" / "rates.json"


# What a dispatched run's process loads before its first stage: the cell flow's imports.
STARTUP_IMPORTS = "import torch, prefect, zarr, cabi_core.pipeline.stages, flows.single"


def startup_seconds(cache: str | Path | None = None, log=print) -> float:
    """A run's start-up here: a fresh Python process importing torch, Prefect and the cell flow
    (what each dispatched run pays on its machine before its first stage), measured once per CPU
    and Python and kept in ``cache`` beside the stage rates."""
    path = Path(cache) if cache else None
    known: dict[str, Any] = json.loads(path.read_text()) if path and path.exists() else {}
    key = f"startup:{digest({'cpu': detect().cpu, 'python': sys.version, 'exe': sys.executable})}"
    if key not in known:
        log("measuring a run's start-up (a fresh process importing torch, Prefect and the cell flow) …")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", STARTUP_IMPORTS], check=True, capture_output=True, timeout=600)
        known[key] = {"seconds": time.perf_counter() - t0}
        if path:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(known, indent=1))
    return float(known[key]["seconds"])


# Cores the Prefect server (SQLite) and the workers' own processes take while cells run: CPU
# seconds over wall, measured by ``benchmarks/scale_out.py`` (2 workers, 4 quick cells, whose
# short stages make the most state changes per second: the heaviest case; Intel Xeon, 2 cores).
ORCHESTRATION_CORES = 0.12


def shared_machine_wall(
    durations: list[float], slots: int, cores: int, orchestration: float = ORCHESTRATION_CORES
) -> float:
    """Wall time of the runs ``slots`` at a time on one machine of ``cores`` that also runs the
    server and workers: each run gets at most one core of what the orchestration leaves."""
    running = max(1, min(slots, len(durations)))
    per_run = min(1.0, max(cores - orchestration, 0.1) / running)
    return makespan(durations, slots) / per_run


def makespan(durations: list[float], slots: int, busy: Sequence[float] = ()) -> float:
    """Wall time of independent jobs on ``slots`` workers, longest first to the freest worker;
    ``busy``: the seconds left to jobs already running, each holding a worker until then."""
    if not durations and not busy:
        return 0.0
    n = max(1, slots, len(busy))
    free = [*busy, *[0.0] * (n - len(busy))]
    heapq.heapify(free)
    for d in sorted(durations, reverse=True):
        heapq.heappush(free, heapq.heappop(free) + d)
    return max(free)


def plan(
    cells: list[CellConfig],
    *,
    parallelism: int,
    dataset_dir: str | None = None,
    cache: str | Path | None = None,
    done: set[str] | None = None,
    log=print,
    units: list[list[CellConfig]] | None = None,
    precision: str = "fp32",
    startup: float = 0.0,
    progress: Mapping[str, Mapping[str, float]] | None = None,
    remeasure: bool = False,
) -> dict[str, Any]:
    """Per-cell stage estimates and the grid's wall time on ``parallelism`` units at a time (as
    many machines, or cores of one). ``units`` (default: one per cell) are what runs as one flow:
    a unit of S > 1 cells trains its seeds together, so it is priced with the stacked rate and
    scheduled as one job. ``startup``: the seconds each unit's run pays before its first stage.
    ``progress`` (by cell id: the share of each stage a store holds, :mod:`flows.grid.committed`)
    is taken off: a committed stage costs 0, one a checkpoint holds half of, half. ``busy_rates``
    in the result: the load per core of each measurement taken on a busy machine."""
    units = units or [[c] for c in cells]
    rates = measured_rates([(u[0], len(u)) if len(u) > 1 else u[0] for u in units], cache, log, precision, remeasure)
    rows_of = functools.cache(lambda task: dataset_rows(task, dataset_dir))
    estimates = []
    unit_seconds = [0.0] * len(units)
    unit_rates = [rates[rates_key(unit[0], len(unit), precision)] for unit in units]
    held = progress or {}
    for i, cfg, stages in priced_stages(units, unit_rates, lambda task: rows_of(task)[0], held, done):
        estimate = CellEstimate(
            cfg.label,
            *rows_of(cfg.task),
            stages,
            cell_id(cfg) in (done or set()),
            cfg.task,
            dict(held.get(cell_id(cfg), {})),
        )
        estimates.append(estimate)
        unit_seconds[i] += estimate.seconds
    durations = [seconds + startup for seconds in unit_seconds if seconds]
    return {
        "cells": estimates,
        "rates": {k: r.to_dict() for k, r in rates.items()},
        "busy_rates": [r.load_per_core for r in rates.values() if r.busy],
        "parallelism": parallelism,
        "cpu_seconds": sum(durations),
        "wall_seconds": makespan(durations, parallelism),
        "one_machine_wall_seconds": shared_machine_wall(durations, parallelism, os.cpu_count() or 1),
        "orchestration_cores": ORCHESTRATION_CORES,
        "startup_seconds": startup,
        "runs": len(durations),
        "hardware": detect().to_dict(),
    }


def model_stage_key(cfg: CellConfig, stage: str) -> tuple[str, ...]:
    """What a fitting stage's group is keyed by (its dataset, seed, direction and position in the
    cell's model chain, config): cells that differ only in k, η or the learner share it."""
    kind, direction = stage.removeprefix("fit-").split("-")
    assert cfg.imagination is not None  # only cells that imagine fit models
    config = cfg.dynamics if kind == "dynamics" else cfg.cvae
    position = cfg.imagination.model_directions.index(direction)
    return (cfg.task, str(cfg.seed), kind, direction, str(position), config.model_dump_json())


def priced_stages(
    units: list[list[CellConfig]],
    unit_rates: list[Rates],
    rows: Callable[[str], int],
    progress: Mapping[str, Mapping[str, float]] | None = None,
    done: set[str] | None = None,
) -> Iterator[tuple[int, CellConfig, dict[str, float]]]:
    """(unit index, cell, its stage seconds) in the grid's order, with the work cells share
    priced once: a model stage at the first cell to run that fits it, a rollout at the first of
    the cells to run that share it (:mod:`flows.grid.sharing`), for the rounds the most of them
    keeps. A stage's share in ``progress`` (by cell id) is taken off its price: a committed one
    costs nothing and claims no shared work. A cell in ``done`` runs nothing, so it is priced as
    it would be alone and claims no shared work either."""
    held, finished = progress or {}, done or set()

    def share(cfg: CellConfig, stage: str) -> float:
        return min(1.0, held.get(cell_id(cfg), {}).get(stage, 0.0))

    to_imagine = [c for unit in units for c in unit if cell_id(c) not in finished and share(c, "imagine") < 1.0]
    rounds: dict[str, int] = {}
    for c in to_imagine:
        if (key := rollout_key(c)) is not None and c.imagination is not None:
            rounds[key] = max(rounds.get(key, 0), c.imagination.effective_rounds())
    priced: set[tuple[str, ...]] = set()
    for i, (unit, rates) in enumerate(zip(units, unit_rates, strict=True)):
        for cfg in unit:
            if cell_id(cfg) in finished:
                yield i, cfg, stage_seconds(cfg, rows(cfg.task), rates, len(unit) > 1)
                continue
            key = rollout_key(cfg)
            stages = stage_seconds(cfg, rows(cfg.task), rates, len(unit) > 1, rounds.get(key) if key else None)
            to_run = _priced_once(cfg, {k: v for k, v in stages.items() if share(cfg, k) < 1.0}, priced)
            yield i, cfg, {k: to_run.get(k, 0.0) * (1.0 - share(cfg, k)) for k in stages}


def _priced_once(cfg: CellConfig, stages: dict[str, float], priced: set[tuple[str, ...]]) -> dict[str, float]:
    """``stages`` with the shared stages an earlier cell of the grid already priced at 0 (the
    cell reuses what that cell committed), the others recorded in ``priced``."""
    out = dict(stages)
    for stage in stages:
        if stage.startswith("fit-"):
            key = model_stage_key(cfg, stage)
        elif stage == "imagine":
            key = ("imagine", str(rollout_key(cfg)))
        else:
            continue
        if key in priced:
            out[stage] = 0.0
        priced.add(key)
    return out


def cached_unit_seconds(
    units: list[list[CellConfig]],
    cache: str | Path,
    dataset_dir: str | None = None,
    precision: str = "fp32",
    done: set[str] | None = None,
) -> list[float] | None:
    """Each unit's estimated seconds (cells in ``done`` count 0) from rates already in ``cache``,
    or None when a rate is missing: measuring one runs the real stage code for about a minute,
    too slow for a progress line."""
    path = Path(cache)
    try:
        known: dict[str, dict] = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    keys = [rates_key(unit[0], len(unit), precision) for unit in units]
    if any(key not in known for key in keys):
        return None
    rows = functools.cache(lambda task: dataset_rows(task, dataset_dir)[0])
    out = [0.0] * len(units)
    for i, cfg, stages in priced_stages(units, [Rates(**known[key]) for key in keys], rows, done=done):
        if cell_id(cfg) not in (done or set()):
            out[i] += sum(stages.values())
    return out


def hours(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    if seconds < 3 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} d"
