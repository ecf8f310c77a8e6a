"""The RiskWorld study (CABI appendix A, Figure 4), measured rather than only pictured.

    python -m flows.riskworld --out DIR [--seed S] [--preset paper|quick]

Trains forward/backward ensembles and rollout CVAEs on RiskWorld-random (10^4 random steps,
100 epochs), imagines 10^4 transitions with each method at horizon 3, and writes
DIR/riskworld.png (the Figure 4 panels), DIR/riskworld.csv (region shares and true one-step
errors per method) and DIR/artefacts.zarr (every dataset, model and buffer, with provenance).

The models are fitted by the cells' own chain (:mod:`flows.chain`) with its seed rule: for
``--seed S`` the forward models use seeds 1000·S (dynamics, elites) and 1000·S + 1 (CVAE), the
backward ones 1000·S + 10 and 1000·S + 11; the imagination uses S. The figure and the table are
the ones the grid draws for its RiskWorld cells (:func:`cabi_core.reporting.riskworld.figure_and_table`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import torch
from prefect import flow
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from cabi_core.envs.riskworld import MAX_ACTION, RiskWorldConfig
from cabi_core.imagination import ImaginationConfig
from cabi_core.methods import parse_method
from cabi_core.models.cvae import CVAEConfig
from cabi_core.models.dynamics import DynamicsConfig
from cabi_core.pipeline.layout import stage_ref
from cabi_core.training.settings import Seed
from flows.chain import fit_models, imagine, run_committed
from flows.cli_types import error_line, positive_int, seed_int, thread_count, writable_folder
from flows.server import ServerUnreachable, command_server
from tasks.riskworld import collect_dataset_task, report_task

METHODS = ("forward", "reverse", "bomi", "cabi", "ev20")
DIRECTIONS = ("forward", "backward")


class RiskWorldStudy(BaseModel):
    """Everything the study depends on; ``paper`` values by default."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    out: Path
    seed: Seed = 0
    dataset_steps: int = Field(10_000, ge=100)
    samples: int = Field(10_000, ge=1, description="imagined transitions kept per method")
    horizon: int = Field(3, ge=1, description="forward and backward horizon (appendix A: 3)")
    keep_percent: float = Field(20.0, gt=0, le=100)
    rollout_batch: int = Field(1000, ge=1)
    methods: tuple[str, ...] = METHODS
    dynamics: DynamicsConfig = DynamicsConfig(epochs=100)
    # The figure asks where each method's samples land and how far their rewards are from the
    # true r(s, a), so the model rewards stay unpenalised and the CVAEs trained to their held-out
    # best (the settings docs/riskworld.md was measured with); a cell's defaults are the authors'.
    cvae: CVAEConfig = CVAEConfig(schedule="held_out")
    reward_penalty: float = Field(0.0, ge=0, description="imagination.reward_penalty (cells: 3.0)")
    env: RiskWorldConfig = RiskWorldConfig()
    threads: int = Field(default_factory=lambda: max(1, min(2, os.cpu_count() or 1)), ge=1)

    @field_validator("methods")
    @classmethod
    def _known(cls, methods: tuple[str, ...]) -> tuple[str, ...]:
        for m in methods:
            parse_method(m)
        return methods

    def imagination(self, label: str) -> ImaginationConfig:
        spec = parse_method(label)
        if spec["method"] == "cabi":
            spec["keep_percent"] = self.keep_percent
        base = ImaginationConfig(
            **spec,
            forward_horizon=self.horizon,
            backward_horizon=self.horizon,
            rollout_batch=self.rollout_batch,
            capacity=self.samples,
            rounds=1,
            reward_penalty=self.reward_penalty,
        )
        rounds = math.ceil(self.samples / max(base.yield_per_round(), 1))
        return base.model_copy(update={"rounds": rounds})


def quick_preset(**overrides) -> RiskWorldStudy:
    """Small networks and budgets: the whole study in well under a minute (tests, demos)."""
    values = {
        "dataset_steps": 2000,
        "samples": 2000,
        "rollout_batch": 500,
        "dynamics": DynamicsConfig(ensemble_size=4, num_elites=3, hidden_layers=2, hidden_units=64, epochs=8),
        "cvae": CVAEConfig(schedule="held_out", hidden_units=64, max_steps=400, eval_every=100),
    }
    values.update(overrides)
    return RiskWorldStudy(**values)


@flow(name="riskworld", log_prints=True)
def riskworld_flow(study: RiskWorldStudy) -> dict:
    """The study's stages are the cell stages (cached in ``artefacts.zarr``): a rerun reuses them."""
    torch.set_num_threads(study.threads)
    study.out.mkdir(parents=True, exist_ok=True)
    store_path = str(study.out / "artefacts.zarr")
    seed = study.seed
    data = run_committed(
        collect_dataset_task,
        stage_ref("dataset", store_path, {"steps": study.dataset_steps, "seed": seed, "env": study.env}),
        study.dataset_steps,
        seed,
        study.env,
    )
    models = fit_models(data, store_path, DIRECTIONS, study.dynamics, study.cvae, [MAX_ACTION, MAX_ACTION], seed)
    groups = {"dataset": data.ref}
    imaginations = [study.imagination(label) for label in study.methods]
    for label, config in zip(study.methods, imaginations, strict=True):
        groups[label] = imagine(data, models, store_path, config, seed, also=imaginations).ref
    result = report_task(groups, str(study.out), seed, study.env)
    (study.out / "study.json").write_text(json.dumps(study.model_dump(mode="json"), indent=2))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--seed", type=seed_int, default=0)
    parser.add_argument("--preset", choices=["paper", "quick"], default="paper")
    parser.add_argument("--epochs", type=positive_int, help="override the dynamics epochs")
    parser.add_argument("--threads", type=thread_count, help="torch threads (default: min(2, cores))")
    parser.add_argument("--boundary", choices=["clip", "stay"], help="RiskWorld edge rule")
    parser.add_argument("--reward-on", choices=["next", "current"], help="RiskWorld reward rule")
    args = parser.parse_args(argv)
    try:
        env = RiskWorldConfig(
            **{k: v for k, v in {"boundary": args.boundary, "reward_on": args.reward_on}.items() if v}
        )
        extra = {"threads": args.threads} if args.threads else {}
        study = (quick_preset if args.preset == "quick" else RiskWorldStudy)(
            out=args.out, seed=args.seed, env=env, **extra
        )
        if args.epochs is not None:
            dynamics = DynamicsConfig(**{**study.dynamics.model_dump(), "epochs": args.epochs})
            study = study.model_copy(update={"dynamics": dynamics})
    except ValidationError as err:
        print(f"error: invalid settings: {error_line(err)}", file=sys.stderr)
        return 2
    try:
        writable_folder(args.out)
    except OSError as err:
        print(f"error: --out {args.out} is not a writable folder: {err.strerror or err}", file=sys.stderr)
        return 2
    try:
        with command_server():
            result = riskworld_flow(study)
    except ServerUnreachable as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"csv": result["csv"], "figure": result["figure"], "seed": study.seed}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
