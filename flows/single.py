"""One cell (dataset × seed × learner × method), locally and resumably.

    python -m flows.single --task pen-human
    python -m flows.single --task riskworld-random --preset quick --root runs/cells
    python -m flows.single --task hopper-medium --base iql --method bomi --seed 3

The flow ``cabi-cell`` chains the stages import-dataset → fit-dynamics (forward, backward) →
select-elites → fit-cvae → imagine (the model chain of :mod:`flows.chain`, with its seed rule) →
train-agent → evaluate; each commits one Zarr group under ``--root`` (see :mod:`cabi_core.pipeline.layout`). Rerunning the same command reuses every committed stage
(Prefect shows them Cached) and resumes agent training from its last checkpoint. The last line
printed is one JSON object: task, seed, base, method, score and where the artefacts are.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from prefect import flow
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.runtime import flow_run
from pydantic import Field

from cabi_core.datasets.errors import DatasetError
from cabi_core.datasets.registry import get_spec
from cabi_core.hardware import device_info, resolve_device
from cabi_core.imagination import ImaginationConfig
from cabi_core.pipeline.config import CellConfig, CellRequest, DeviceSetting
from cabi_core.pipeline.layout import Committed, StageRef, cell_id, cell_store, data_store, stage_ref
from cabi_core.pipeline.stages import dataset_fingerprint
from cabi_core.reporting.cell_page import cell_page, terminal_summary
from cabi_core.reporting.settings_page import cell_settings
from cabi_core.storage import store
from cabi_core.storage.lease import stage_lease
from cabi_core.training.recording import FRAME_SIZE, MAX_FRAMES, RecordingUnavailable, check_recordable
from flows.chain import StageRunner, fit_models, imagine, run_committed
from flows.cli_types import error_line, seed_int, thread_count
from flows.command_line import check_dataset, check_root, default_root, parse_overrides
from flows.model_cli import MappingFlag, add_model_flags, given_fields
from flows.server import ServerUnreachable, command_server
from flows.transient import with_retries
from tasks.cache import stage_is_committed
from tasks.cell import evaluate_task, import_dataset_task, record_episode_task, train_agent_task, train_agents_task
from tasks.run_log import artifact_key, run_logger


def cell_run_name(cell: CellConfig | dict[str, Any]) -> str:
    """A cell's flow-run name, 'hopper-medium-seed3-td3_bc-cabi': given at creation by the grid
    and again by the run itself, so a queued run already says which cell it is."""
    cell = cell.model_dump() if hasattr(cell, "model_dump") else dict(cell)
    return f"{cell.get('task')}-seed{cell.get('seed')}-{cell.get('base')}-{cell.get('method')}"


def seeds_run_name(cells: list[CellConfig] | list[dict[str, Any]]) -> str:
    """The flow-run name of cells trained together: 'hopper-medium-seeds0,1,2-td3_bc-cabi'."""
    dumped = [c.model_dump() if hasattr(c, "model_dump") else dict(c) for c in cells]
    first = dumped[0] if dumped else {}
    seeds = ",".join(str(c.get("seed")) for c in dumped)
    return f"{first.get('task')}-seeds{seeds}-{first.get('base')}-{first.get('method')}"


def _cell_run_name() -> str:
    return cell_run_name(flow_run.parameters.get("cell", {}))


def _directions(cfg: CellConfig) -> list[str]:
    return list(cfg.imagination.model_directions) if cfg.imagination is not None else []


def _max_action(task: str) -> list[float]:
    spec = get_spec(task)
    return [spec.max_action] * spec.act_dim


@flow(name="cabi-cell", flow_run_name=_cell_run_name, log_prints=True)
def cell_flow(
    cell: CellConfig,
    root: str,
    dataset_dir: str | None = None,
    dataset_file: str | None = None,
    device: DeviceSetting = "auto",
    record_episode: bool = False,
    imagine_with: list[ImaginationConfig] | None = None,
) -> dict[str, Any]:
    """Every stage of one cell, on ``device`` (resolved here, on the machine that runs the cell);
    returns the evaluate stage's summary plus the store location. ``record_episode`` renders one
    episode of the final evaluation; it is checked here, before the first stage, so a machine
    that cannot render refuses it before training rather than after. ``imagine_with``: the
    imagination of other cells of this dataset and seed (a grid's other k values) whose buffers
    this cell's rollout makes too, when they share it."""
    cfg = CellConfig.model_validate(cell)
    if record_episode:
        check_recordable(cfg.task)
    where = run_device(device)
    prepared = prepare_cell(cfg, root, dataset_dir, dataset_file, where, imagine_with or ())
    return finish_cell(cfg, prepared, where, record_episode)


def run_device(setting: str) -> str:
    """The concrete device of a run's setting (``cpu`` or ``cuda:N``), logged once."""
    device = str(resolve_device(setting))
    run_logger().info("computing on %s (device setting %s)", device, setting)
    return device


class Prepared(NamedTuple):
    """A cell up to its agent: the committed dataset and imagined buffer, and the train stage's ref."""

    data: Committed
    imagined: Committed | None
    train: StageRef


def prepare_cell(
    cfg: CellConfig,
    root: str,
    dataset_dir: str | None = None,
    dataset_file: str | None = None,
    device: str = "cpu",
    imagine_with: Sequence[ImaginationConfig] = (),
    run: StageRunner = run_committed,
) -> Prepared:
    """The stages before the agent: dataset, models and imagination (none for a plain learner),
    the models fitted and rolled out on the resolved ``device``; the buffers of ``imagine_with``
    that share this cell's rollout are made from it (:func:`flows.chain.imagine`). ``run`` runs
    each stage (:func:`flows.chain.run_committed`; ``--plan`` passes one that only reads the store)."""
    seed, cell_path = cfg.seed, cell_store(root, cfg.task, cfg.seed)
    fingerprint = dataset_fingerprint(cfg.task, seed, dataset_dir, dataset_file)
    data = run(
        import_dataset_task,
        stage_ref("dataset", data_store(root, cfg.task), fingerprint),
        cfg.task,
        seed,
        dataset_dir,
        dataset_file,
    )
    imagined = None
    if cfg.imagination is not None:
        models = fit_models(
            data, cell_path, _directions(cfg), cfg.dynamics, cfg.cvae, _max_action(cfg.task), seed, device, run
        )
        imagined = imagine(data, models, cell_path, cfg.imagination, seed, device, imagine_with, run)
    train_inputs = {"data": data, **({"imagined": imagined} if imagined else {})}
    train = stage_ref(
        "train", cell_path, {"base": cfg.base, "train": cfg.train, "seed": seed, "task": cfg.task}, train_inputs
    )
    return Prepared(data, imagined, train)


def evaluate_ref(cfg: CellConfig, trained: Committed) -> StageRef:
    """The final evaluation's stage: its episodes and seed, over the committed agent."""
    return stage_ref(
        "evaluate", trained.ref.store, {"episodes": cfg.train.final_eval_episodes, "seed": cfg.seed}, {"train": trained}
    )


def finish_cell(cfg: CellConfig, prepared: Prepared, device: str = "cpu", record: bool = False) -> dict[str, Any]:
    """The agent (reused when a stacked-seed stage has trained it), the evaluation, the recorded
    episode if asked for, and the record."""
    data, imagined = prepared.data, prepared.imagined
    trained = run_committed(
        train_agent_task,
        prepared.train,
        data.ref,
        imagined.ref if imagined else None,
        cfg.model_dump(mode="json"),
        device,
    )
    scored = run_committed(
        evaluate_task,
        evaluate_ref(cfg, trained),
        trained.ref,
        cfg.model_dump(mode="json"),
        device,
    )
    episode = (
        run_committed(
            record_episode_task,
            stage_ref(
                "episode",
                prepared.train.store,
                {"size": FRAME_SIZE, "max_frames": MAX_FRAMES, "seed": cfg.seed},
                {"train": trained, "evaluate": scored},
            ),
            trained.ref,
            scored.ref,
            cfg.model_dump(mode="json"),
        )
        if record
        else None
    )
    summary = _record_cell(
        cfg, scored.ref, imagined.ref.group if imagined else None, device, episode.ref.group if episode else None
    )
    _score_artifact(cfg, summary)
    _page_artifact(cfg, summary)
    return {**summary, "run_url": flow_run.ui_url}


def _seeds_run_name() -> str:
    return seeds_run_name(flow_run.parameters.get("cells", []))


@flow(name="cabi-seeds", flow_run_name=_seeds_run_name, log_prints=True)
def seeds_flow(
    cells: list[CellConfig],
    root: str,
    dataset_dir: str | None = None,
    precision: str = "fp32",
    device: DeviceSetting = "auto",
    record_episode: bool = False,
    imagine_with: list[ImaginationConfig] | None = None,
) -> list[dict[str, Any]]:
    """Cells that differ only in their seed, their agents trained together (one stacked
    computation, ``cabi_core.agents.stacked``). Each cell keeps its own stages and groups, so the
    unit of caching is still the cell: a cell run alone afterwards finds everything Cached, and a
    cell trained alone before is left as it is. ``imagine_with`` as for :func:`cell_flow`, for
    every seed."""
    cfgs = [CellConfig.model_validate(c) for c in cells]
    if len({c.model_copy(update={"seed": 0}).model_dump_json() for c in cfgs}) != 1:
        raise ValueError("seeds_flow takes cells that differ only in their seed")
    if record_episode:
        check_recordable(cfgs[0].task)
    where = run_device(device)
    prepared = [prepare_cell(c, root, dataset_dir, device=where, imagine_with=imagine_with or ()) for c in cfgs]
    if sum(not stage_is_committed(p.train) for p in prepared) >= 2:
        # a re-run of finished cells shows only Cached stages, not an empty stacked task
        _train_together(cfgs, prepared, precision, where)
    return [finish_cell(c, p, where, record_episode) for c, p in zip(cfgs, prepared, strict=True)]


def _train_together(cfgs: list[CellConfig], prepared: list[Prepared], precision: str, device: str) -> None:
    with_retries(
        lambda: train_agents_task(
            [p.train for p in prepared],
            [p.data.ref for p in prepared],
            [p.imagined.ref if p.imagined else None for p in prepared],
            [c.model_dump(mode="json") for c in cfgs],
            precision,
            device,
        ),
        what="stage train-agents-stacked",
        log=run_logger(),
    )


def _record_cell(
    cfg: CellConfig, scored: StageRef, imagine_group: str | None, device: str, episode_group: str | None
) -> dict[str, Any]:
    """The cell's result as a committed group ``results/<cell id>`` in its store (for reports)."""
    group_attrs = store.open_root(scored.store, mode="r")[scored.group].attrs
    summary = {
        **dict(group_attrs["summary"]),
        "cell_id": cell_id(cfg),
        "store": scored.store,
        "k": cfg.imagination.keep_percent if cfg.imagination else None,
        "eta": cfg.train.eta,
        "evaluate_group": scored.group,
        "imagine_group": imagine_group,
        "episode_group": episode_group,
        "label": cfg.label,
    }
    name = f"results/{cell_id(cfg)}"
    with stage_lease(scored.store, name) as held:
        group = store.begin_group(store.open_root(scored.store), name)
        provenance = store.provenance(**device_info(torch.device(device)))
        held.ensure_held()  # a lease lost meanwhile: the new holder's record stands
        store.commit_group(group, {"summary": summary, "cell": cfg, "provenance": provenance})
    return summary


def _score_artifact(cfg: CellConfig, summary: dict[str, Any]) -> None:
    row = {k: summary[k] for k in ("task", "seed", "base", "method", "score", "last_mean_score", "final_train_score")}
    # the cell id tells apart cells that differ only in k, η, preset or a setting
    create_table_artifact(
        key=artifact_key("cell", cfg.task, cfg.base, cfg.method, f"seed{cfg.seed}", cell_id(cfg)[:8]),
        table=[row],
        description=f"normalised score of {cfg.label} ({cfg.preset} preset)",
    )


def _page_artifact(cfg: CellConfig, summary: dict[str, Any]) -> None:
    """The cell's page on the dashboard (``cabi_core.reporting.cell_page``); a convenience, so a
    failure to draw it is logged, never the cell's failure."""
    try:
        create_markdown_artifact(
            key=artifact_key("cell-page", cfg.task, cfg.base, cfg.method, f"seed{cfg.seed}", cell_id(cfg)[:8]),
            markdown=cell_page(cfg, summary),
            description=f"{cfg.label}: settings beside the paper's, learning curve, models",
        )
    except Exception as err:
        run_logger().warning("%s: the cell's page was not published (%s)", cfg.label, err)


class CellJob(CellRequest):
    """A one-cell command whole: the cell asked for, where its artefacts and data are, where it
    computes and whether it records an episode. The command line's flags are generated from
    these fields; the cell itself reaches the flow resolved, as :class:`CellConfig`."""

    root: str | None = Field(None, description="artefact root (default: $CABI_ROOT or ~/.local/share/cabi)")
    dataset_dir: str | None = Field(None, description="folder with D4RL files")
    dataset_file: str | None = Field(None, description="an explicit dataset file")
    device: DeviceSetting = Field(
        "auto",
        description="where the models and the learner compute: auto (a CUDA GPU when torch sees one, else the "
        "CPU), cpu, cuda or cuda:N",
    )
    record_episode: bool = Field(
        False,
        description="render one episode of the final evaluation as a GIF (MuJoCo and Adroit; needs EGL or OSMesa)",
    )

    def request(self) -> CellRequest:
        return CellRequest.model_validate(self.model_dump(include=set(CellRequest.model_fields)))


MAPPING_FLAGS = {
    "overrides": MappingFlag(
        "--set",
        "SECTION.KEY=JSON",
        "override a setting, e.g. --set dynamics.epochs=20 --set train.steps=50000",
        parse_overrides,
    )
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m flows.single", description=__doc__.split("\n\n")[0])
    add_model_flags(p, CellJob, MAPPING_FLAGS, types={"seed": seed_int})
    p.add_argument("--threads", type=thread_count, default=1, help="torch threads (default 1)")
    p.add_argument(
        "--show-settings",
        action="store_true",
        help="print the cell's fully resolved settings as one JSON object and exit (runs nothing)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        job = CellJob(**given_fields(args, CellJob, MAPPING_FLAGS))
        cfg = job.resolve()
        device = str(resolve_device(job.device))  # a device this machine lacks: one line, nothing started
        if job.record_episode:
            check_recordable(cfg.task)
    except (ValueError, RecordingUnavailable) as err:
        print(f"error: {error_line(err)}", file=sys.stderr)
        return 2
    if args.show_settings:
        print(json.dumps(cell_settings(cfg), indent=2))
        return 0
    torch.set_num_threads(args.threads)
    try:
        root = check_root(job.root or default_root())
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        # before any Prefect server starts: missing or bad data is the data layer's one clear line,
        # and no stage has written anything yet
        dataset_fingerprint(cfg.task, cfg.seed, job.dataset_dir, job.dataset_file)
        check_dataset(cfg.task, job.dataset_dir, job.dataset_file)
        with command_server():
            summary = cell_flow(
                cell=cfg,
                root=root,
                dataset_dir=job.dataset_dir,
                dataset_file=job.dataset_file,
                device=device,
                record_episode=job.record_episode,
            )
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    except ServerUnreachable as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {
                "task": summary["task"],
                "seed": summary["seed"],
                "base": summary["base"],
                "method": summary["method"],
                "score": summary["score"],
                "last_mean_score": summary["last_mean_score"],
                "store": summary["store"],
            }
        )
    )
    # a person's summary on stderr (stdout stays one JSON line); a temporary server's link dies with it
    lasting = os.environ.get("PREFECT_API_URL")
    print(terminal_summary(cfg, summary, summary.get("run_url") if lasting else None), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
