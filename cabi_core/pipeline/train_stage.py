"""What training a learner needs around the loop, without Prefect: the run's set-up (data, η,
learner choice, environment, checkpoint place) and what is kept of it afterwards.

Two callers share it. A cell's train stage (:class:`CellRun`) reads its data from committed store
groups and commits the learner and its evaluations into its own group; its checkpoint lives beside
the store (:func:`checkpoint_path`). A learner-alone run (:class:`RequestRun`, ``flows.train``)
reads a registry dataset and writes ``results.json`` / ``curve.csv`` / ``checkpoint.pt`` into a
run folder (:func:`run_dir`). Both train with :mod:`cabi_core.training.loop`'s one loop: one learner,
or several seeds as one stacked computation, whose per-seed results are kept exactly as each
seed's own run keeps them.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import zarr
from pydantic import Field

from cabi_core.agents import LEARNERS, Learner, LearnerConfig, choose_learner, make_learner
from cabi_core.agents.stacked import runs_fused_adam
from cabi_core.datasets import load_dataset
from cabi_core.datasets.registry import get_spec
from cabi_core.envs import make_env
from cabi_core.hardware import PrecisionSetting, choose_precision, detect
from cabi_core.pipeline.config import Base, CellConfig
from cabi_core.pipeline.layout import StageRef, digest
from cabi_core.pipeline.stages import committed_group
from cabi_core.storage import store
from cabi_core.training.checkpoint import previous_generation
from cabi_core.training.evaluation import episode_seeds, evaluate
from cabi_core.training.job import SeedRun, TrainingJob, train_offline, train_offline_seeds
from cabi_core.training.loop import TrainResult, derive_seed, save_results
from cabi_core.training.mixing import load_imagined
from cabi_core.training.recording import record_episode
from cabi_core.training.settings import TrainConfig, TrainSettings

log = logging.getLogger("cabi.train")

Log = logging.Logger | logging.LoggerAdapter
OnEval = Callable[[dict[str, Any]], None]


def stacked_layout(seeds: Sequence[int], precision: str) -> dict[str, Any]:
    """How seeds trained together were computed, stored with each seed's result."""
    return {
        "layout": "stacked",
        "seeds_together": list(seeds),
        "precision": precision,
        "fused_adam": runs_fused_adam(precision),
        "hardware": detect().to_dict(),
    }


# ---- a cell's train stage --------------------------------------------------------------------


def checkpoint_path(ref: StageRef) -> Path:
    """Where a stage's checkpoints (a learner's, a dynamics fit's) live while it runs: next to a
    local store, or under ``$CABI_CHECKPOINT_DIR`` (default ~/.cache/cabi/checkpoints) for a
    remote root.

    The path belongs to the stage's slot, and the run id in the file holds the stage key (which
    changes whenever an input is recomputed), so a file there of another run can only be left
    over from inputs since recomputed: training sets it aside and starts fresh (restart_stale).
    """
    if "://" not in ref.store:
        return Path(ref.store).parent / "checkpoints" / Path(ref.store).stem / f"{ref.group.replace('/', '-')}.pt"
    base = Path(os.environ.get("CABI_CHECKPOINT_DIR", Path.home() / ".cache" / "cabi" / "checkpoints"))
    return base / digest(ref.store) / f"{ref.group.replace('/', '-')}.pt"


def cell_run_info(ref: StageRef) -> dict[str, str]:
    """The run info a cell's learner checkpoints under: its train stage's key."""
    return {"key": ref.key}


def drop_checkpoint(path: Path) -> None:
    """Remove a finished stage's checkpoint and the older generation a stacked run keeps (files
    set aside as unreadable or stale stay, for whoever reads the warning that named them)."""
    path.unlink(missing_ok=True)
    previous_generation(path).unlink(missing_ok=True)


def learner_bytes(learner: Learner) -> np.ndarray:
    """The learner's state dict as ``torch.save`` bytes, for a uint8 store array."""
    buf = io.BytesIO()
    torch.save(learner.state_dict(), buf)
    return np.frombuffer(buf.getvalue(), dtype=np.uint8).copy()


def cell_learner_config(cfg: CellConfig, domain: str | None = None) -> LearnerConfig:
    """The learner config a cell trains with (its resolved preset and overrides)."""
    domain = domain or get_spec(cfg.task).domain
    return choose_learner(cfg.base, domain, cfg.task, cfg.train.learner_preset, cfg.train.learner_overrides)[1]


class CellRun:
    """What one cell's agent training needs, read once: the real and imagined data, the learner
    config, the checkpoint path; and how its group is written (the same for both layouts).

    ``reals`` is shared by the seeds of one dataset trained together, so they hold one copy.
    ``device`` is where the learner trains (the data stays in host memory until the sampler)."""

    def __init__(
        self,
        ref: StageRef,
        data: StageRef | dict,
        imagined: StageRef | dict | None,
        cell: dict,
        reals: dict | None = None,
        device: torch.device | None = None,
    ) -> None:
        self.ref, self.data_ref, self.imagined_ref, self.cell = ref, data, imagined, cell
        self.device = device or torch.device("cpu")
        self.cfg = cfg = CellConfig.model_validate(cell)
        self.spec = get_spec(cfg.task)
        self.train_config: TrainConfig = cfg.train.for_seed(cfg.seed)
        self.learner_config = cell_learner_config(cfg, self.spec.domain)
        self.checkpoint = checkpoint_path(ref)
        self.info = cell_run_info(ref)
        self._data: tuple[Any, Any, np.ndarray] | None = None
        self._reals = {} if reals is None else reals  # (store, group) → (real transitions, episode returns)

    def env_factory(self) -> Any:
        return make_env(self.spec.name)

    def _load(self) -> tuple[Any, Any, np.ndarray]:
        if self._data is None:  # read when the stage computes, not when it is reused
            ref = StageRef.model_validate(self.data_ref)
            if (ref.store, ref.group) not in self._reals:
                real_group = committed_group(ref)
                self._reals[(ref.store, ref.group)] = (
                    store.read_transitions(real_group),
                    np.asarray(real_group["episodes/returns"][...]),
                )
            real, returns = self._reals[(ref.store, ref.group)]
            im = store.read_transitions(committed_group(self.imagined_ref)) if self.imagined_ref else None
            self._data = (real, im, returns)
        return self._data

    real = property(lambda self: self._load()[0])
    imagined = property(lambda self: self._load()[1])
    returns = property(lambda self: self._load()[2])

    def seed_run(self) -> SeedRun:
        """This cell's seed as a part of a training job: its data, settings and checkpoint."""
        return SeedRun(self.train_config, self.real, self.imagined, self.returns, self.checkpoint, self.info)

    def job(self, together: Sequence[CellRun] = (), precision: str = "fp32") -> TrainingJob:
        """The training job of this cell, or of the cells ``together`` (this one first) that differ
        only in their seed. ``restart_stale``: see :func:`checkpoint_path`, another run's file there
        is left over."""
        runs = together or [self]
        return TrainingJob(
            base=self.cfg.base,
            seeds=tuple(run.seed_run() for run in runs),
            env_factory=self.env_factory,
            learner_config=self.learner_config,
            normalizer=self.spec.normalized_score,
            device=self.device,
            precision=precision,
            progress=False,
            restart_stale=True,
        )

    def train(self, group: zarr.Group, on_eval: OnEval | None = None, log: Log = log) -> dict[str, Any]:
        """Train (or continue) this cell's learner alone and write its group; returns its attrs."""
        learner, result = train_offline(self.job(), on_eval=on_eval)
        return self.write(group, learner, result, log=log)

    def write(
        self, group: zarr.Group, learner: Learner, result: TrainResult, layout: dict | None = None, log: Log = log
    ) -> dict[str, Any]:
        """Store the learner's state and evaluations in ``group``; returns the group's attrs."""
        store.write_arrays(
            group,
            {
                "learner_state": learner_bytes(learner),
                "eval_step": np.asarray([e["step"] for e in result.evals], np.int64),
                "eval_score": np.asarray([e["score"] for e in result.evals], np.float64),
                "eval_mean_return": np.asarray([e["mean_return"] for e in result.evals], np.float64),
            },
        )
        log.info(
            "%s: final score %.1f, mean of last %d %.1f%s",
            self.cfg.label,
            result.final_score,
            min(self.cfg.train.last_evals, len(result.evals)),
            result.last_mean_score,
            f" (resumed at step {result.resumed_from})" if result.resumed_from else "",
        )
        return {
            "learner": self.cfg.base,
            "learner_config": learner.config.model_dump(mode="json"),
            "train": self.train_config.run_fields(),
            "evals": result.evals,
            "resumed_from": result.resumed_from,
            "layout": layout or {"layout": "single"},
            "summary": {
                "final_score": result.final_score,
                "last_mean_score": result.last_mean_score,
                "resumed_from": result.resumed_from,
                "train_seconds": result.seconds,
            },
        }


def train_cells_stacked(
    runs: Sequence[CellRun], groups: Sequence[zarr.Group], precision: str, log: Log = log
) -> list[dict[str, Any]]:
    """Cells that differ only in their seed trained as one stack; each group written as its own
    train stage writes it (plus the layout). Returns each group's attrs, in order."""
    first = runs[0]
    seeds = [r.cfg.seed for r in runs]
    # bf16 only when asked for, and possible
    precision = choose_precision(cast(PrecisionSetting, precision), guard_passed=False, device=first.device)
    log.info("training seeds %s of %s together (%s, on %s)", seeds, first.cfg.label, precision, first.device)
    stack, results = train_offline_seeds(first.job(runs, precision))
    layout = stacked_layout(seeds, precision)
    return [
        run.write(group, stack.member(i), result, layout, log=log)
        for i, (run, group, result) in enumerate(zip(runs, groups, results, strict=False))
    ]


def load_learner(train: StageRef | dict, cell: dict, device: torch.device | None = None) -> tuple[Learner, zarr.Group]:
    """The trained learner from the train stage's committed state (weights_only load), on
    ``device`` (default the CPU); the stored state is in host memory whatever trained it."""
    cfg = CellConfig.model_validate(cell)
    group = committed_group(train)
    spec = get_spec(cfg.task)
    learner_cfg = LEARNERS[cfg.base][1].model_validate(group.attrs["learner_config"])
    learner = make_learner(cfg.base, spec.obs_dim, spec.act_dim, learner_cfg, seed=0).to(device or torch.device("cpu"))
    state = torch.load(io.BytesIO(np.asarray(group["learner_state"][...]).tobytes()), weights_only=True)
    learner.load_state_dict(state)
    return learner, group


def evaluate_cell(
    group: zarr.Group, train: StageRef | dict, cell: dict, log: Log = log, device: torch.device | None = None
) -> dict[str, Any]:
    """A fresh seeded evaluation of the trained policy (on ``device``; the environments on the
    CPU): the cell's normalised score."""
    cfg = CellConfig.model_validate(cell)
    spec = get_spec(cfg.task)
    learner, train_group = load_learner(train, cell, device)
    episodes = cfg.train.final_eval_episodes
    result = evaluate(
        learner.act,
        lambda: make_env(spec.name),
        episodes=episodes,
        seed=derive_seed(cfg.seed, 7),
        normalizer=spec.normalized_score,
    )
    store.write_arrays(
        group, {"returns": np.asarray(result.returns, np.float64), "lengths": np.asarray(result.lengths, np.int64)}
    )
    trained = train_group.attrs["summary"]
    summary = {
        "task": cfg.task,
        "seed": cfg.seed,
        "base": cfg.base,
        "method": cfg.method,
        "preset": cfg.preset,
        "score": result.score,
        "mean_return": result.mean_return,
        "final_train_score": trained["final_score"],
        "last_mean_score": trained["last_mean_score"],
        "episodes": episodes,
    }
    log.info("%s: normalised score %.1f over %d episodes", cfg.label, result.score, episodes)
    return {"cell": cfg, "evaluation": result.to_dict(), "summary": summary}


def record_cell_episode(
    group: zarr.Group, train: StageRef | dict, evaluation: StageRef | dict, cell: dict, log: Log = log
) -> dict[str, Any]:
    """The final evaluation's first episode of the trained policy as a GIF (``gif``: its bytes),
    its return beside the one the evaluation recorded for that episode."""
    cfg = CellConfig.model_validate(cell)
    learner, _ = load_learner(train, cell)  # rendering is on the CPU: so is the policy's one row a step
    seed = derive_seed(cfg.seed, 7)  # the evaluate stage's seed
    recording = record_episode(learner.act, cfg.task, episode_seeds(seed, 1)[0], seed)
    store.write_arrays(group, {"gif": np.frombuffer(recording.gif, np.uint8)})
    evaluated = committed_group(evaluation)
    summary = {**recording.summary(), "evaluation_return": float(np.asarray(evaluated["returns"][0]))}
    log.info(
        "%s: recorded an episode (return %.1f; the evaluation's %.1f), %d frames, %.0f kB",
        cfg.label,
        recording.episode_return,
        summary["evaluation_return"],
        recording.frames,
        len(recording.gif) / 1024,
    )
    return {"cell": cfg, "summary": summary}


# ---- a learner alone (flows.train) ------------------------------------------------------------


def run_dir(
    out: str, name: str, base: str, preset: str, eta: float, imagined: str | None, steps: int, seed: int
) -> Path:
    """A learner-alone run's folder: one per dataset, learner choice, η, budget, buffer and seed."""
    tag = f"{base}-{preset}-eta{eta:g}-{steps}"
    if imagined:
        tag += "-im" + hashlib.sha1(str(Path(imagined).resolve()).encode()).hexdigest()[:8]
    return Path(out) / name / tag / f"seed{seed}"


class TrainRequest(TrainSettings):
    """One learner-alone run: the training settings plus what names its data and its folder.
    η may be left open: 1 without an imagined buffer, Table 7's with one."""

    task: str
    base: Base
    eta: float | None = Field(None, gt=0, le=1, description="None: 1, or Table 7's with an imagined buffer")  # type: ignore[assignment]  # open here, resolved before training
    imagined: str | None = None
    out: str = "runs/train"
    dataset_dir: str | None = None
    dataset_file: str | None = None


class RequestRun:
    """A learner-alone run's set-up: the dataset, η, the learner config, the folder per seed and
    the stored summary (the same for one seed and for seeds trained together). A generated dataset
    is drawn per seed, so each seed of a stack trains on its own draw, as it would alone."""

    def __init__(self, request: TrainRequest, seeds: Sequence[int]) -> None:
        r = self.r = request
        self.seeds = [int(s) for s in seeds]
        self.data = self.load(self.seeds[0])
        self.spec = spec = self.data.spec
        self.eta = r.eta if r.eta is not None else (spec.real_ratio(r.base) if r.imagined else 1.0)
        self.preset, self.learner_config = choose_learner(
            r.base, spec.domain, spec.name, r.learner_preset, r.learner_overrides
        )
        self.imagined = load_imagined(r.imagined) if r.imagined else None
        self.info = {
            "dataset": spec.name,
            "source": self.data.source,
            "path": str(self.data.path),
            "base": r.base,
            "preset": self.preset,
            "imagined": r.imagined,
            "learner_overrides": dict(r.learner_overrides),
        }

    def load(self, seed: int) -> Any:
        r = self.r
        return load_dataset(r.task, dataset_dir=r.dataset_dir, file=r.dataset_file, seed=seed)

    def env_factory(self) -> Any:
        return make_env(self.spec.name)

    def config(self, seed: int) -> TrainConfig:
        return self.r.for_seed(seed, eta=self.eta)

    def where(self, seed: int) -> Path:
        return run_dir(
            self.r.out, self.spec.name, self.r.base, self.preset, self.eta, self.r.imagined, self.r.steps, seed
        )

    def log_start(self, log: Log) -> None:
        im = self.imagined
        log.info(
            "training %s (%s) on %s: %d real%s transitions, eta=%g, %d steps, seeds %s → %s",
            self.r.base,
            self.preset,
            self.spec.name,
            len(self.data.transitions),
            f" + {len(im)} imagined" if im is not None else "",
            self.eta,
            self.r.steps,
            self.seeds,
            self.where(self.seeds[0]).parent,
        )

    def finish(
        self, log: Log, seed: int, learner_config: LearnerConfig, result: TrainResult, extra: dict | None = None
    ) -> dict[str, Any]:
        summary = {
            **self.info,
            "eta": self.eta,
            "seed": seed,
            "train_config": self.config(seed).run_fields(),
            "learner_config": learner_config.model_dump(mode="json"),
            "out": str(self.where(seed)),
            **(extra or {}),
        }
        save_results(result, self.where(seed), summary)
        log.info(
            "%s on %s seed %d: final score %.1f, mean of last %d evals %.1f",
            self.r.base,
            self.spec.name,
            seed,
            result.final_score,
            min(self.r.last_evals, len(result.evals)),
            result.last_mean_score,
        )
        return {
            **summary,
            "final_score": result.final_score,
            "last_mean_score": result.last_mean_score,
            "evals": len(result.evals),
            "resumed_from": result.resumed_from,
            "train_seconds": result.seconds,
        }

    def job(self, precision: str = "fp32", progress: bool = True, device: torch.device | None = None) -> TrainingJob:
        """The training job of this run's seeds, each checkpointing in its own folder."""
        generated = self.data.source == "generated"
        datasets = [self.data] + [self.load(s) if generated else self.data for s in self.seeds[1:]]
        return TrainingJob(
            base=self.r.base,
            seeds=tuple(
                SeedRun(
                    self.config(s),
                    data.transitions,
                    self.imagined,
                    data.episode_returns,
                    self.where(s) / "checkpoint.pt",
                    self.info,
                )
                for s, data in zip(self.seeds, datasets, strict=True)
            ),
            env_factory=self.env_factory,
            learner_config=self.learner_config,
            normalizer=self.spec.normalized_score,
            device=device,
            precision=precision,
            progress=progress,
        )


def train_request(
    request: TrainRequest | dict,
    seeds: Sequence[int],
    precision: str = "auto",
    progress: bool = True,
    log: Log = log,
    device: torch.device | None = None,
) -> list[dict[str, Any]]:
    """Train a learner alone for each seed: one seed on its own, several as one stacked computation
    (each seed's checkpoint, results.json and curve.csv where its single-seed run puts them, so a
    single-seed rerun of any seed continues from it), on ``device``. Returns each seed's summary."""
    run = RequestRun(TrainRequest.model_validate(request), seeds)
    run.log_start(log)
    if len(run.seeds) == 1:
        learner, result = train_offline(run.job(progress=progress, device=device))
        return [run.finish(log, run.seeds[0], learner.config, result)]
    # the bf16 learner guard is pending
    precision = choose_precision(cast(PrecisionSetting, precision), guard_passed=False, device=device)
    log.info("stacked seeds %s in %s on %s", run.seeds, precision, detect().summary())
    stack, results = train_offline_seeds(run.job(precision, progress, device))
    layout = stacked_layout(run.seeds, precision)
    return [run.finish(log, s, stack.config, r, layout) for s, r in zip(run.seeds, results, strict=False)]
