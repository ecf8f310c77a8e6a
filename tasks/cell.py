"""The stages of one cell as Prefect tasks: import dataset, fit dynamics, select elites, fit
CVAEs, imagine and filter, train the agent, evaluate.

Every task is thin and has the same shape: its first argument ``ref`` names the group it owns
(:class:`~cabi_core.plan.StageRef`); if that group is already committed with the ref's key the
task reuses it, otherwise it wipes the group, calls ``cabi_core`` and commits. Tasks pass refs,
never arrays. Prefect shows a task Cached exactly when its group is committed
(:class:`~tasks.cache.CommittedStage`); results are tiny JSON dicts.
"""

from __future__ import annotations

import io
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import zarr
from prefect import task
from prefect.cache_policies import NONE

from cabi_core import store
from cabi_core.lease import stage_lease
from cabi_core.plan import StageRef, digest
from tasks.cache import CommittedStage
from tasks.reporting import run_logger, stage_progress

STAGE_TASK = dict(cache_policy=CommittedStage(), persist_result=True, result_serializer="json")


def run_stage(ref: StageRef, compute: Callable[[zarr.Group], dict[str, Any]]) -> dict[str, Any]:
    """Reuse the committed group or (re)compute it; returns the ref, token and the summary."""
    ref = StageRef.model_validate(ref)
    root = store.open_root(ref.store)
    store.repair_parents(root, ref.group)  # a reused group must show up in listings (reports) too
    token = store.committed_token(root, ref.group, ref.key, verify=True)
    if token is None:
        with stage_lease(ref.store, ref.group):  # one computer per group; waiters then reuse it
            return _compute_stage(ref, root, compute)
    run_logger().info("%s: reusing the committed group %s", ref.stage, ref.group)
    return _summary(ref, root[ref.group].attrs, token)


def _compute_stage(ref: StageRef, root: zarr.Group, compute: Callable[[zarr.Group], dict[str, Any]]) -> dict:
    root = store.open_root(ref.store)  # reopened: another process may have committed meanwhile
    token = store.committed_token(root, ref.group, ref.key, verify=True)
    if token is not None:
        run_logger().info("%s: committed by another run while we waited; reusing it", ref.stage)
        return _summary(ref, root[ref.group].attrs, token)
    group = store.begin_group(root, ref.group)
    started = time.time()
    return _commit_computed(ref, group, compute(group), started)


def _commit_computed(ref: StageRef, group: zarr.Group, attrs: dict[str, Any], started: float) -> dict[str, Any]:
    """Commit a computed group with the stage's bookkeeping (inputs, timings, provenance)."""
    attrs.update(stage=ref.stage, inputs=ref.inputs, started_at=started, ended_at=time.time(),
                 seconds=time.time() - started,
                 provenance=store.provenance(torch_threads=torch.get_num_threads()))
    token = store.commit_stage(group, ref.key, attrs)
    return _summary(ref, group.attrs, token)


def _summary(ref: StageRef, attrs: Any, token: str) -> dict[str, Any]:
    return {"ref": ref.model_dump(), "token": token, "summary": dict(attrs.get("summary", {}))}


def committed_group(ref: StageRef | dict):
    """The group of a committed input stage (refused if it is not committed with its key)."""
    ref = StageRef.model_validate(ref)
    root = store.open_root(ref.store, mode="r")
    if store.committed_token(root, ref.group, ref.key) is None:
        raise RuntimeError(f"input {ref.stage} ({ref.store}/{ref.group}) is not committed")
    return root[ref.group]




# ---- dataset ---------------------------------------------------------------------------------


@task(name="import-dataset", **STAGE_TASK)
def import_dataset_task(ref: StageRef, task: str, seed: int, dataset_dir: str | None = None,
                        dataset_file: str | None = None) -> dict[str, Any]:
    """Copy the dataset (D4RL file, Minari, rebuilt, or generated) into the store."""
    from cabi_core.datasets import describe, load_dataset

    def compute(group: zarr.Group) -> dict[str, Any]:
        ds = load_dataset(task, dataset_dir=dataset_dir, file=dataset_file, seed=seed, progress=False)
        store.write_transitions(group, ds.transitions)
        # a child group: read_transitions reads only the group's own arrays
        store.write_arrays(group.require_group("episodes"),
                           {"returns": np.asarray(ds.episode_returns, np.float64)})
        info = describe(ds)
        return {"dataset": info, "summary": {"transitions": len(ds.transitions), "source": ds.source}}

    return run_stage(ref, compute)


def dataset_fingerprint(task: str, seed: int, dataset_dir: str | None, dataset_file: str | None) -> dict:
    """What identifies the dataset's content: the file's size and sha256, or the generator's seed.

    Raises the data layer's clear :class:`DatasetNotFoundError` when the data is missing.
    """
    from cabi_core.datasets.locate import locate, sha256_file
    from cabi_core.datasets.registry import get_spec

    spec = get_spec(task)
    if spec.domain == "toy" and dataset_file is None:
        return {"task": spec.name, "generated": True, "seed": seed}
    hit = locate(spec, file=dataset_file, dataset_dir=dataset_dir, download=None, progress=True)
    path = Path(hit.path)
    return {"task": spec.name, "file": path.name, "size": path.stat().st_size, "sha256": sha256_file(path)}


# ---- models ----------------------------------------------------------------------------------


def _commit_model(group: zarr.Group, model: Any, report: Any, seed: int) -> dict[str, Any]:
    arrays, meta = model.to_arrays()
    store.write_arrays(group, arrays)
    return {"model": meta, "report": report.to_dict(), "seed": seed}


@task(name="fit-dynamics", **STAGE_TASK)
def fit_dynamics_task(ref: StageRef, data: StageRef, direction: str, config: dict, seed: int) -> dict:
    from cabi_core.dynamics import DynamicsConfig, fit_dynamics

    cfg = DynamicsConfig.model_validate(config)

    def compute(group: zarr.Group) -> dict[str, Any]:
        transitions = store.read_transitions(committed_group(data))
        with stage_progress(cfg.epochs, f"dynamics {direction}", unit="epoch") as bar:
            model, report = fit_dynamics(
                transitions, direction, cfg, seed,
                progress=lambda e, loss, mse: bar.update_to(e + 1, loss=f"{loss:.3f}", holdout_mse=f"{mse:.4f}"),
            )
        run_logger().info("%s ensemble: %d epochs, %.0f samples/s", direction, report.epochs_run,
                          report.samples_per_second)
        attrs = _commit_model(group, model, report, seed)
        attrs["summary"] = {"epochs": report.epochs_run, "samples_per_second": report.samples_per_second}
        return attrs

    return run_stage(ref, compute)


def load_dynamics(ref: StageRef | dict, elites: StageRef | dict | None = None):
    """The fitted ensemble, with the elites of the select-elites stage when given."""
    from cabi_core.dynamics import DynamicsModel

    group = committed_group(ref)
    meta = dict(group.attrs["model"])
    if elites is not None:
        chosen = committed_group(elites).attrs
        meta.update(elites=list(chosen["elites"]), holdout_mse=list(chosen["holdout_mse"]))
    return DynamicsModel.from_arrays(store.read_arrays(group), meta)


@task(name="select-elites", **STAGE_TASK)
def select_elites_task(ref: StageRef, data: StageRef, dynamics: StageRef, seed: int) -> dict:
    """Rank all members on the fit's 1000-transition hold-out and keep the best ``num_elites``.

    The hold-out is redrawn with the fit's seed, so this is the split the members never trained
    on; the errors are recomputed from the stored weights (a check that they round-tripped).
    """
    from cabi_core.dynamics import reselect_elites, split_holdout

    def compute(group: zarr.Group) -> dict[str, Any]:
        model = load_dynamics(dynamics)
        _, hold = split_holdout(store.read_transitions(committed_group(data)), model.config, seed)
        chosen = reselect_elites(model, hold)
        store.write_arrays(group, {"holdout_mse": np.asarray(chosen.holdout_mse, np.float64)})
        run_logger().info("%s elites %s of %d (hold-out %d)", model.direction, chosen.elites,
                          model.config.ensemble_size, len(hold))
        return {"elites": chosen.elites, "holdout_mse": chosen.holdout_mse, "holdout_size": len(hold),
                "summary": {"elites": chosen.elites,
                            "elite_mse": float(np.mean([chosen.holdout_mse[i] for i in chosen.elites]))}}

    return run_stage(ref, compute)


@task(name="fit-cvae", **STAGE_TASK)
def fit_cvae_task(ref: StageRef, data: StageRef, direction: str, max_action: list[float],
                  config: dict, seed: int) -> dict:
    from cabi_core.cvae import CVAEConfig, fit_rollout_policy

    cfg = CVAEConfig.model_validate(config)

    def compute(group: zarr.Group) -> dict[str, Any]:
        transitions = store.read_transitions(committed_group(data))
        with stage_progress(cfg.max_steps, f"cvae {direction}", unit="step") as bar:
            policy, report = fit_rollout_policy(
                transitions, direction, np.asarray(max_action, np.float32), cfg, seed,
                progress=lambda step, loss: bar.update_to(step, holdout_loss=f"{loss:.4f}"),
            )
        attrs = _commit_model(group, policy, report, seed)
        attrs["summary"] = {"steps": report.steps_run, "best_holdout_loss": report.best_holdout_loss}
        return attrs

    return run_stage(ref, compute)


# ---- imagination -----------------------------------------------------------------------------


@task(name="imagine", **STAGE_TASK)
def imagine_task(ref: StageRef, data: StageRef, models: dict[str, StageRef], config: dict,
                 seed: int) -> dict:
    """Roll out with the method's directions and filter; ``models`` maps 'dynamics-forward',
    'elites-forward', 'cvae-forward' (and the backward ones) to their refs."""
    from cabi_core.cvae import RolloutPolicy
    from cabi_core.imagination import ImaginationConfig, ImaginationModels, imagine

    cfg = ImaginationConfig.model_validate(config)

    def compute(group: zarr.Group) -> dict[str, Any]:
        pieces = ImaginationModels()
        for d in ("forward", "backward"):
            if f"dynamics-{d}" in models:
                setattr(pieces, f"{d}_model", load_dynamics(models[f"dynamics-{d}"], models.get(f"elites-{d}")))
            if f"cvae-{d}" in models:
                g = committed_group(models[f"cvae-{d}"])
                setattr(pieces, f"{d}_policy", RolloutPolicy.from_arrays(store.read_arrays(g), g.attrs["model"]))
        transitions = store.read_transitions(committed_group(data))
        with stage_progress(cfg.effective_rounds(), f"imagine {cfg.method}", unit="round") as bar:
            buffer = imagine(transitions, pieces, cfg, seed, progress=lambda r, total: bar.update_to(r))
        store.write_transitions(group, buffer)
        run_logger().info("%s: %d imagined transitions", cfg.method, len(buffer))
        return {"config": cfg, "samples": len(buffer), "seed": seed,
                "direction_codes": {"forward": 0, "backward": 1},
                "summary": {"samples": len(buffer)}}

    return run_stage(ref, compute)


# ---- agent -----------------------------------------------------------------------------------


def checkpoint_path(ref: StageRef) -> Path:
    """Where training checkpoints live while the stage runs: next to a local store, or under
    ``$CABI_CHECKPOINT_DIR`` (default ~/.cache/cabi/checkpoints) for a remote root.

    The path belongs to the stage's slot, and the run id in the file holds the stage key (which
    changes whenever an input is recomputed), so a file there of another run can only be left
    over from inputs since recomputed: training sets it aside and starts fresh (restart_stale).
    """
    if "://" not in ref.store:
        return Path(ref.store).parent / "checkpoints" / Path(ref.store).stem / f"{ref.group.replace('/', '-')}.pt"
    base = Path(os.environ.get("CABI_CHECKPOINT_DIR", Path.home() / ".cache" / "cabi" / "checkpoints"))
    return base / digest(ref.store) / f"{ref.group.replace('/', '-')}.pt"


def _learner_bytes(learner: Any) -> np.ndarray:
    buf = io.BytesIO()
    torch.save(learner.state_dict(), buf)
    return np.frombuffer(buf.getvalue(), dtype=np.uint8).copy()


@task(name="train-agent", **STAGE_TASK)
def train_agent_task(ref: StageRef, data: StageRef, imagined: StageRef | None, cell: dict) -> dict:
    """The η-mixed learner run; resumes from its checkpoint after a kill (exactly, per seed)."""
    from cabi_core.training import train_offline

    run = _AgentRun(StageRef.model_validate(ref), data, imagined, cell)

    def compute(group: zarr.Group) -> dict[str, Any]:
        with stage_progress(run.cfg.train.steps, f"{run.cfg.base} {run.cfg.task}", unit="step") as bar:
            learner, result = train_offline(
                run.cfg.base, run.real, env_factory=run.env_factory, train_config=run.train_config,
                learner_config=run.learner_config, imagined=run.imagined, episode_returns=run.returns,
                normalizer=run.spec.normalized_score, checkpoint_path=run.checkpoint, progress=False,
                run_info=run.info, on_eval=lambda rec: bar.update_to(rec["step"], score=f"{rec['score']:.1f}"),
                restart_stale=True,  # see checkpoint_path: another run's file there is left over
            )
        return run.write(group, learner, result)

    out = run_stage(ref, compute)
    drop_checkpoint(run.checkpoint)  # the group holds the final state
    return out


def drop_checkpoint(path: Path) -> None:
    """Remove a finished stage's checkpoint and the older generation a stacked run keeps (files
    set aside as unreadable or stale stay, for whoever reads the warning that named them)."""
    from cabi_core.checkpoint import previous_generation

    path.unlink(missing_ok=True)
    previous_generation(path).unlink(missing_ok=True)


@task(name="train-agents-stacked", cache_policy=NONE, persist_result=False)
def train_agents_task(refs: list[StageRef], datas: list[StageRef], imagined: list[StageRef | None],
                      cells: list[dict], precision: str = "fp32") -> list[dict]:
    """The train stages of several cells that differ only in their seed, computed as one stacked
    computation (``cabi_core.seed_training``); each cell's group is committed exactly as its own
    ``train-agent`` stage would commit it (plus the layout), so the cells' own stages then find
    it done. Holds every cell's lease while it trains; cells already committed are left alone."""
    from contextlib import ExitStack

    reals: dict = {}
    runs = [_AgentRun(StageRef.model_validate(r), d, im, c, reals) for r, d, im, c in zip(refs, datas, imagined, cells)]
    leases = ExitStack()
    with leases:
        for run in sorted(runs, key=lambda r: (r.ref.store, r.ref.group)):  # one order: no deadlock
            leases.enter_context(stage_lease(run.ref.store, run.ref.group))
        todo = [r for r in runs if store.committed_token(store.open_root(r.ref.store), r.ref.group, r.ref.key,
                                                          verify=True) is None]
        if len(todo) >= 2:
            return _train_stacked(todo, precision)
    # nothing or one seed left: the cell's own stage does it (after the leases are let go)
    return [train_agent_task.fn(r.ref, r.data_ref, r.imagined_ref, r.cell) for r in todo]


def _train_stacked(todo: list[_AgentRun], precision: str) -> list[dict]:
    from cabi_core.hardware import choose_precision, detect
    from cabi_core.seed_training import train_offline_seeds

    precision = choose_precision(precision, guard_passed=False)  # bf16 only when asked for, and possible
    first = todo[0]
    groups = [store.begin_group(store.open_root(r.ref.store), r.ref.group) for r in todo]
    started = time.time()
    run_logger().info("training seeds %s of %s together (%s)", [r.cfg.seed for r in todo], first.cfg.label,
                      precision)
    stack, results = train_offline_seeds(
        first.cfg.base, [r.real for r in todo], [r.cfg.seed for r in todo], env_factory=first.env_factory,
        train_config=first.train_config, learner_config=first.learner_config,
        imagined=[r.imagined for r in todo], episode_returns=[r.returns for r in todo],
        normalizer=first.spec.normalized_score, checkpoint_paths=[r.checkpoint for r in todo],
        precision=precision, progress=False, run_infos=[r.info for r in todo], restart_stale=True)
    layout = {"layout": "stacked", "seeds_together": [r.cfg.seed for r in todo], "precision": precision,
              "hardware": detect().to_dict()}
    out = []
    for i, (run, group, result) in enumerate(zip(todo, groups, results)):
        out.append(_commit_computed(run.ref, group, run.write(group, stack.member(i), result, layout), started))
        drop_checkpoint(run.checkpoint)
    return out


class _AgentRun:
    """What one cell's agent training needs, read once: the real and imagined data, the learner
    config, the checkpoint path; and how its group is written (the same for both layouts)."""

    def __init__(self, ref: StageRef, data: StageRef | dict, imagined: StageRef | dict | None, cell: dict,
                 reals: dict | None = None) -> None:
        from cabi_core.config import CellConfig
        from cabi_core.datasets.registry import get_spec
        from cabi_core.envs import make_env
        from cabi_core.training import TrainConfig

        self.ref, self.data_ref, self.imagined_ref, self.cell = ref, data, imagined, cell
        self.cfg = cfg = CellConfig.model_validate(cell)
        self.spec = get_spec(cfg.task)
        self.env_factory = lambda: make_env(self.spec.name)
        t = cfg.train
        self.train_config = TrainConfig(steps=t.steps, batch_size=t.batch_size, eta=t.eta, eval_every=t.eval_every,
                                        eval_episodes=t.eval_episodes, last_evals=t.last_evals, seed=cfg.seed)
        self.learner_config = _learner_config(cfg, self.spec.domain)
        self.checkpoint = checkpoint_path(ref)
        self.info = {"key": ref.key}
        self._data = None
        self._reals = {} if reals is None else reals  # (store, group) → (real transitions, episode returns)

    def _load(self) -> tuple[Any, Any, np.ndarray]:
        if self._data is None:  # read when the stage computes, not when it is reused
            ref = StageRef.model_validate(self.data_ref)
            if (ref.store, ref.group) not in self._reals:  # seeds of one dataset share one copy
                real_group = committed_group(ref)
                self._reals[(ref.store, ref.group)] = (store.read_transitions(real_group),
                                                       np.asarray(real_group["episodes/returns"][...]))
            real, returns = self._reals[(ref.store, ref.group)]
            im = store.read_transitions(committed_group(self.imagined_ref)) if self.imagined_ref else None
            self._data = (real, im, returns)
        return self._data

    real = property(lambda self: self._load()[0])
    imagined = property(lambda self: self._load()[1])
    returns = property(lambda self: self._load()[2])

    def write(self, group: zarr.Group, learner: Any, result: Any, layout: dict | None = None) -> dict[str, Any]:
        t = self.cfg.train
        store.write_arrays(group, {
            "learner_state": _learner_bytes(learner),
            "eval_step": np.asarray([e["step"] for e in result.evals], np.int64),
            "eval_score": np.asarray([e["score"] for e in result.evals], np.float64),
            "eval_mean_return": np.asarray([e["mean_return"] for e in result.evals], np.float64),
        })
        run_logger().info("%s: final score %.1f, mean of last %d %.1f%s", self.cfg.label, result.final_score,
                          min(t.last_evals, len(result.evals)), result.last_mean_score,
                          f" (resumed at step {result.resumed_from})" if result.resumed_from else "")
        return {"learner": self.cfg.base, "learner_config": learner.config.model_dump(mode="json"),
                "train": self.train_config.model_dump(), "evals": result.evals, "resumed_from": result.resumed_from,
                "layout": layout or {"layout": "single"},
                "summary": {"final_score": result.final_score, "last_mean_score": result.last_mean_score,
                            "resumed_from": result.resumed_from}}


def _learner_config(cfg: Any, domain: str) -> Any:
    from cabi_core.agents import resolve_config
    from cabi_core.agents import default_preset

    preset = cfg.train.learner_preset or default_preset(cfg.base, domain)
    return resolve_config(cfg.base, preset, **cfg.train.learner_overrides)


def load_learner(train: StageRef | dict, cell: dict):
    """The trained learner from the train stage's committed state (weights_only load)."""
    from cabi_core.agents import make_learner
    from cabi_core.config import CellConfig
    from cabi_core.datasets.registry import get_spec

    cfg = CellConfig.model_validate(cell)
    group = committed_group(train)
    spec = get_spec(cfg.task)
    learner_cfg = type(_learner_config(cfg, spec.domain)).model_validate(group.attrs["learner_config"])
    learner = make_learner(cfg.base, spec.obs_dim, spec.act_dim, learner_cfg, seed=0)
    state = torch.load(io.BytesIO(np.asarray(group["learner_state"][...]).tobytes()), weights_only=True)
    learner.load_state_dict(state)
    return learner, group


@task(name="evaluate", **STAGE_TASK)
def evaluate_task(ref: StageRef, train: StageRef, cell: dict) -> dict:
    """A fresh seeded evaluation of the final policy: the cell's normalised score."""
    from cabi_core.config import CellConfig
    from cabi_core.datasets.registry import get_spec
    from cabi_core.envs import make_env
    from cabi_core.evaluation import evaluate
    from cabi_core.training import derive_seed

    cfg = CellConfig.model_validate(cell)

    def compute(group: zarr.Group) -> dict[str, Any]:
        spec = get_spec(cfg.task)
        learner, train_group = load_learner(train, cell)
        result = evaluate(learner.act, lambda: make_env(spec.name), episodes=cfg.train.final_eval_episodes,
                          seed=derive_seed(cfg.seed, 7), normalizer=spec.normalized_score)
        store.write_arrays(group, {"returns": np.asarray(result.returns, np.float64),
                                   "lengths": np.asarray(result.lengths, np.int64)})
        trained = train_group.attrs["summary"]
        summary = {"task": cfg.task, "seed": cfg.seed, "base": cfg.base, "method": cfg.method,
                   "preset": cfg.preset, "score": result.score, "mean_return": result.mean_return,
                   "final_train_score": trained["final_score"], "last_mean_score": trained["last_mean_score"],
                   "episodes": cfg.train.final_eval_episodes}
        run_logger().info("%s: normalised score %.1f over %d episodes", cfg.label, result.score,
                          cfg.train.final_eval_episodes)
        return {"cell": cfg, "evaluation": result.to_dict(), "summary": summary}

    return run_stage(ref, compute)
