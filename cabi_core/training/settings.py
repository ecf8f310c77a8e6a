"""The one typed description of a learner's training run.

:class:`TrainSettings` is what a cell config holds and what a learner-alone run is asked for:
the budget, the η mix, the evaluation schedule and the learner preset with its overrides. A
stage key hashes it, so its fields are exactly the experiment's settings and nothing else.
:class:`TrainConfig` is the same settings for one seed, what the training loop runs; a checkpoint
carries :meth:`TrainConfig.run_fields` as its run id, the loop's own fields only, so a change to
the settings the loop does not read (the evaluate stage's episodes, the learner choice, which is
checked through the learner's own config) never orphans a checkpoint.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

# A run's seed reaches torch's, NumPy's and the simulators' generators, some after an offset
# (an evaluation episode's, a rebuilt dataset's second policy's); below 2**31 every one of them
# takes it, so a seed is bounded where it is parsed rather than failing after the data are written.
SEED_MAX = 2**31 - 1
Seed = Annotated[int, Field(ge=0, le=SEED_MAX, description=f"0 to {SEED_MAX}")]

# the settings the training loop reads; with the seed, a checkpoint's run id
LOOP_FIELDS = ("steps", "batch_size", "eta", "eval_every", "eval_episodes", "last_evals")


class TrainSettings(BaseModel):
    """The base learner's run: budget, evaluation, and the learner preset with overrides."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    steps: int = Field(1_000_000, ge=1, description="gradient steps (paper: 1M)")
    batch_size: int = Field(256, ge=1)
    eta: float = Field(1.0, gt=0, le=1, description="real share of each batch")
    eval_every: int = Field(5000, ge=1)
    eval_episodes: int = Field(
        10, ge=1, description="episodes per intermediate evaluation (authors' code: 100; fewer to save CPU time)"
    )
    last_evals: int = Field(10, ge=1, description="the result's 'mean of the last evaluations'")
    final_eval_episodes: int = Field(100, ge=1, description="episodes of the evaluate stage (authors' code: 100)")
    learner_preset: str | None = Field(
        None, description="None: the learner's default preset (resolve_cell names it, so keys are concrete)"
    )
    learner_overrides: dict[str, Any] = Field(default_factory=dict)

    def for_seed(self, seed: int, **changes: Any) -> TrainConfig:
        """These settings (with ``changes``) as one seed's run."""
        own = {name: getattr(self, name) for name in TrainSettings.model_fields}
        return TrainConfig.model_validate({**own, **changes, "seed": seed})


class TrainConfig(TrainSettings):
    """One seed's run of :class:`TrainSettings`: what the training loop takes."""

    seed: Seed = 0

    def run_fields(self) -> dict[str, Any]:
        """The loop's settings and the seed: a checkpoint's run id and a run's stored summary."""
        return {name: getattr(self, name) for name in (*LOOP_FIELDS, "seed")}

    def shared(self) -> dict[str, Any]:
        """Everything but the seed: what the seeds of one stacked run must have in common."""
        return self.model_dump(exclude={"seed"})
