"""Prefect flow: rebuild one D4RL dataset offline with D4RL's recipe, in cached stages.

    python -m flows.rebuild --task hopper-expert --policy FILE [--steps N] [--out DIR] [--seed S]
    python -m flows.rebuild --task hopper-medium-expert --policy MEDIUM.npz --expert-policy EXPERT.npz
    python -m flows.rebuild --task door-cloned --human-file door-v0_demos_clipped.hdf5
    python -m flows.rebuild --task hopper-random

The output is ``<out>/<name>.hdf5`` in D4RL layout (``--out`` default: ``$CABI_REBUILT_DIR`` or
``~/.cabi/rebuilt``, where ``load_dataset`` looks for rebuilt copies). Intermediate stage files go
to ``<out>/.stages/``. Rerunning with the same inputs reuses committed stages.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from prefect import flow

from cabi_core.datasets.rebuilding import recipes
from cabi_core.datasets.registry import get_spec
from flows.cli_types import positive_int, seed_int
from tasks.rebuild import cloned_stage, collect_stage, medium_expert_stage, medium_replay_stage


@flow(name="cabi-rebuild")
def rebuild_flow(
    task: str,
    policy: str | None = None,
    expert_policy: str | None = None,
    human_file: str | None = None,
    steps: int | None = None,
    seed: int = 0,
    out: str | None = None,
    progress: bool = False,
    sac_kwargs: dict | None = None,
) -> dict:
    spec = get_spec(task)
    recipe = check_inputs(spec.name, policy, expert_policy, human_file)
    out_path = recipes.default_out_path(spec, out)
    stages = out_path.parent / ".stages"
    if recipe == "random":
        ref = collect_stage(spec.name, str(out_path), policy=None, steps=steps, seed=seed, progress=progress)
    elif recipe in ("policy", "adroit-expert"):
        ref = collect_stage(spec.name, str(out_path), policy=policy, steps=steps, seed=seed, progress=progress)
    elif recipe == "medium-expert":
        med = collect_stage(
            f"{spec.task}-medium",
            str(stages / f"{spec.task}-medium.hdf5"),
            policy=policy,
            steps=steps,
            seed=seed,
            progress=progress,
        )
        exp = collect_stage(
            f"{spec.task}-expert",
            str(stages / f"{spec.task}-expert.hdf5"),
            policy=expert_policy,
            steps=steps,
            seed=seed + 1000,
            progress=progress,
        )
        ref = medium_expert_stage(spec.name, med, exp, str(out_path), seed=seed)
    elif recipe == "cloned":
        assert human_file is not None  # check_inputs
        ref = cloned_stage(spec.name, human_file, str(out_path), steps=steps, seed=seed, progress=progress)
    elif recipe == "medium-replay":
        ref = medium_replay_stage(spec.name, str(out_path), seed=seed, sac_kwargs=sac_kwargs, progress=progress)
    else:
        raise recipes.RebuildError(f"{spec.name}: nothing to rebuild (recipe {recipe})")
    return ref


def input_flag(name: str) -> str:
    """The command-line flag of a recipe's input (``expert_policy`` → ``--expert-policy``)."""
    return "--" + name.replace("_", "-")


def check_inputs(task: str, policy: str | None, expert_policy: str | None, human_file: str | None) -> str:
    """The dataset's recipe, once the files it needs are named and exist; raises RebuildError
    (one line) otherwise, so a command line is refused before any flow or server starts."""
    spec = get_spec(task)
    recipe = recipes.recipe_for(spec.name)
    given_by_input = {"policy": policy, "expert_policy": expert_policy, "human_file": human_file}
    for name, what in recipes.needed_inputs(spec.name):
        given, flag = given_by_input[name], input_flag(name)
        if not given:
            raise recipes.RebuildError(f"{spec.name} needs {flag} FILE ({what})")
        if not Path(given).is_file():
            raise recipes.RebuildError(f"{flag} {given}: no such file")
    return recipe


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.rebuild", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help="dataset name, e.g. hopper-expert (or hopper-expert-v0)")
    p.add_argument("--policy", help="mlp-policy/1 .npz (expert/medium; the medium one for medium-expert)")
    p.add_argument("--expert-policy", help="expert mlp-policy/1 .npz for medium-expert")
    p.add_argument("--human-file", help="D4RL human HDF5 for the cloned recipe")
    p.add_argument("--steps", type=positive_int, help="rows to collect (default: D4RL's size)")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--out", help="output directory")
    p.add_argument("--sac-steps", type=positive_int, help="medium-replay: SAC environment steps (default: D4RL's size)")
    p.add_argument(
        "--sac-target-score", type=float, help="medium-replay: stop at the first evaluation with this normalised score"
    )
    p.add_argument(
        "--sac-eval-every",
        type=positive_int,
        help="medium-replay: environment steps between evaluations (default 10000); a finer grid "
        "stops closer to --sac-target-score",
    )
    p.add_argument("--progress", action="store_true")
    a = p.parse_args(argv)
    try:
        check_inputs(a.task, a.policy, a.expert_policy, a.human_file)
    except (recipes.RebuildError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # why: torch after the arguments are checked: bad input exits without it
    import torch

    torch.set_num_threads(1)
    sac = {
        k: v
        for k, v in (
            ("total_steps", a.sac_steps),
            ("target_score", a.sac_target_score),
            ("eval_every", a.sac_eval_every),
        )
        if v is not None
    }
    try:
        ref = rebuild_flow(
            task=a.task,
            policy=a.policy,
            expert_policy=a.expert_policy,
            human_file=a.human_file,
            steps=a.steps,
            seed=a.seed,
            out=a.out,
            progress=a.progress,
            sac_kwargs=sac,
        )
    except recipes.RebuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(ref, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
