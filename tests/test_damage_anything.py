"""Damage anything: one file of a quick cell's store or checkpoints is truncated, filled with
garbage or deleted, and the cell is rerun. Each rerun must exit 0 without a traceback, log a
warning naming what was damaged, recompute only the damaged stage and the stages after it (the
metadata of a store's root or of a stage family is rewritten: nothing recomputed), and end with
every group's checksums and the score equal to those of the undamaged run.

Checkpoints exist only while a train stage runs (a finished one removes them), so their cases
start from a cell SIGKILLed in training after its first checkpoint (``CABI_FAULT_AT``); ``stale``
deletes the imagine group there instead, which leaves a valid checkpoint of the old inputs.

The default run has one case per kind; ``-m slow`` damages N >= 30 files chosen at random
across every stage, the dataset group, the metadata files and the checkpoints, prints the seed
of the choice (``CABI_DAMAGE_SEED`` repeats it) and a table of the outcomes.
"""

from __future__ import annotations

import os
import random
import re
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import pytest

from cabi_core.storage import store
from tests.helpers import cli_env, committed_groups, damage, last_json, run_quick_cell

CELL = Path("riskworld-random")
CHECKPOINTS = CELL / "checkpoints" / "seed0"


class Prepared(NamedTuple):
    root: Path
    groups: dict[str, dict]  # committed_groups(): "seed0.zarr/train" → token and checksums
    summary: dict | None  # the finished cell's printed record (None for the killed one)


@dataclass(frozen=True)
class Case:
    source: str  # "finished" or "killed": the prepared root the case starts from
    file: str  # the damaged file, relative to the root (a glob in the fixed cases)
    how: str  # "truncate", "garbage", "delete"; or "stale": the imagine group deleted instead


@dataclass
class Outcome:
    case: Case
    file: str
    rc: int = 0
    recomputed: set[str] = field(default_factory=set)
    identical: bool = False
    problems: list[str] = field(default_factory=list)


@pytest.fixture(scope="module")
def finished(tmp_path_factory, api_url) -> Prepared:
    tmp = tmp_path_factory.mktemp("finished")
    out = run_quick_cell(tmp / "root", cli_env(tmp, api_url))
    assert out.returncode == 0, out.stderr[-3000:]
    return Prepared(tmp / "root", committed_groups(tmp / "root"), last_json(out.stdout))


@pytest.fixture(scope="module")
def killed(tmp_path_factory, api_url) -> Prepared:
    """Killed at update 200 of 300: the step-150 checkpoint written, the train group not committed."""
    tmp = tmp_path_factory.mktemp("killed")
    out = run_quick_cell(tmp / "root", {**cli_env(tmp, api_url), "CABI_FAULT_AT": "update:200"})
    assert out.returncode == -9, out.stderr[-3000:]
    assert len(list((tmp / "root" / CHECKPOINTS).glob("*.pt"))) == 1
    return Prepared(tmp / "root", committed_groups(tmp / "root"), None)


def dependents(root: Path) -> dict[str, set[str]]:
    """stage → the stages fed by it, directly or not (from the input tokens each commit records)."""
    groups = committed_groups(root)
    by_token = {g["token"]: name for name, g in groups.items()}
    feeds: dict[str, set[str]] = {name: set() for name in groups}
    for name in groups:
        zroot = store.open_root(root / CELL / name.split("/")[0], mode="r")
        (slot,) = zroot[name.split("/")[1]].group_keys()
        for token in zroot[f"{name.split('/')[1]}/{slot}"].attrs.get("inputs", {}).values():
            feeds[by_token[token]].add(name)
    closure = {}
    for name in feeds:
        seen, todo = set(), [name]
        while todo:
            for nxt in feeds[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        closure[name] = seen
    return closure


def expected(case: Case, file: str, root: Path, graph: dict[str, set[str]]) -> tuple[str | None, set[str]]:
    """What a warning must name, and which stages must be recomputed."""
    if case.how == "stale":
        return file, {"seed0.zarr/imagine"} | graph["seed0.zarr/imagine"]
    if case.source == "killed":  # a checkpoint: the train stage was never committed
        return (None if case.how == "delete" else file), {"seed0.zarr/train"} | graph["seed0.zarr/train"]
    parts = Path(file).relative_to(CELL).parts  # (store, stage, slot, array, ...)
    if parts[-1] == store.META and len(parts) <= 3:  # a store's root or a stage family
        return "/".join(parts), set()
    group, stage = "/".join(parts[:3]), "/".join(parts[:2])
    if case.how == "delete" and not any(p.is_file() for p in (root / CELL / group).rglob("*")):
        return None, set()  # its only file: the group is gone, which is an ordinary deletion
    return group, ({stage} | graph[stage]) if stage in graph else set()


def apply(case: Case, root: Path, rng: random.Random) -> str:
    """Damage the case's file under ``root``; returns it, relative to the root."""
    (path,) = sorted(root.glob(case.file))
    if case.how == "stale":
        (slot,) = [p for p in (root / CELL / "seed0.zarr" / "imagine").iterdir() if p.is_dir()]
        shutil.rmtree(slot)
    else:
        damage(path, case.how, rng)
    return str(path.relative_to(root))


def check(
    case: Case, prepared: Prepared, reference: Prepared, tmp_path: Path, api_url: str, rng: random.Random
) -> Outcome:
    """Copy the prepared root, damage it, rerun the cell and judge the rerun."""
    root = tmp_path / "root"
    shutil.copytree(prepared.root, root)
    before = committed_groups(root)
    file = apply(case, root, rng)
    name, must_recompute = expected(case, file, root, dependents(reference.root))
    run = run_quick_cell(root, cli_env(tmp_path, api_url))
    outcome = Outcome(case, file, run.returncode)
    if run.returncode != 0 or "Traceback" in run.stderr:
        outcome.problems.append(f"rc {run.returncode}, stderr:\n{run.stderr[-3000:]}")
        return outcome
    warnings = [line for line in run.stderr.splitlines() if "WARNING" in line]
    if name is not None and not any(name in line for line in warnings):
        outcome.problems.append(f"no warning names {name}; warnings: {warnings}")
    judge(outcome, before, committed_groups(root), must_recompute, reference, last_json(run.stdout)["score"])
    if case.source == "killed" and train_summary(root)["resumed_from"] is not None:
        outcome.problems.append("training resumed from a checkpoint that should have been set aside")
    return outcome


def judge(
    outcome: Outcome, before: dict, after: dict, must_recompute: set[str], reference: Prepared, score: float
) -> None:
    """Only the expected stages recomputed, and the artefacts and score of the undamaged run."""
    outcome.recomputed = {g for g in after if before.get(g, {}).get("token") != after[g]["token"]}
    if outcome.recomputed != must_recompute:
        outcome.problems.append(f"recomputed {sorted(outcome.recomputed)}, expected {sorted(must_recompute)}")
    outcome.identical = {g: s["checksums"] for g, s in after.items()} == {
        g: s["checksums"] for g, s in reference.groups.items()
    }
    if not outcome.identical or score != reference.summary["score"]:
        outcome.problems.append("the artefacts or the score differ from the undamaged run's")


def train_summary(root: Path) -> dict:
    train = store.open_root(root / CELL / "seed0.zarr", mode="r")["train"]
    (slot,) = train.group_keys()
    return dict(train[slot].attrs["summary"])


FAST = [
    pytest.param(Case("finished", "riskworld-random/seed0.zarr/imagine/*/zarr.json", "garbage"), id="group-meta"),
    pytest.param(Case("finished", "riskworld-random/seed0.zarr/train/zarr.json", "delete"), id="family-meta"),
    pytest.param(Case("finished", "riskworld-random/seed0.zarr/elites-forward/*/zarr.json", "delete"), id="slot-meta"),
    pytest.param(
        Case("finished", "riskworld-random/data.zarr/dataset/*/observations/c/0/0", "truncate"), id="dataset-chunk"
    ),
    pytest.param(Case("killed", "riskworld-random/checkpoints/seed0/*.pt", "garbage"), id="checkpoint"),
    pytest.param(Case("killed", "riskworld-random/checkpoints/seed0/*.pt", "stale"), id="stale-checkpoint"),
]


@pytest.mark.parametrize("case", FAST)
def test_one_damage_of_each_kind(case, tmp_path, api_url, finished, killed):
    prepared = finished if case.source == "finished" else killed
    outcome = check(case, prepared, finished, tmp_path, api_url, random.Random(0))
    assert not outcome.problems, "\n".join(outcome.problems)


def random_cases(root: Path, rng: random.Random) -> list[Case]:
    """Per stage group (the dataset's too): one metadata file and one chunk (a group of metadata
    alone, ``results/``, one case); every store root's and four stage families' metadata; each
    checkpoint damage, and a stale checkpoint."""
    hows = ["truncate", "garbage", "delete"]
    cases = []
    for group in sorted(p for p in root.glob("riskworld-random/*.zarr/*/*") if p.is_dir()):
        files = [p for p in group.rglob("*") if p.is_file()]
        chunks = [p for p in files if p.name != store.META]
        picks = [rng.choice([p for p in files if p.name == store.META])] + ([rng.choice(chunks)] if chunks else [])
        cases += [Case("finished", str(p.relative_to(root)), rng.choice(hows)) for p in picks]
    for p in sorted(root.glob("riskworld-random/*.zarr/zarr.json")):
        cases.append(Case("finished", str(p.relative_to(root)), rng.choice(hows)))
    for p in rng.sample(sorted(root.glob("riskworld-random/*.zarr/*/zarr.json")), 4):
        cases.append(Case("finished", str(p.relative_to(root)), rng.choice(hows)))
    cases += [Case("killed", f"{CHECKPOINTS}/*.pt", how) for how in [*hows, "stale"]]
    return cases


def table(outcomes: list[Outcome]) -> str:
    rows = [
        "| file | damage | rerun exit 0 | checksums identical | stages recomputed | problems |",
        "|---|---|---|---|---|---|",
    ]
    for o in outcomes:
        recomputed = ", ".join(sorted(g.split("/")[1] for g in o.recomputed)) or "none"
        rows.append(
            f"| {re.sub(r'[0-9a-f]{16}', '<slot>', o.file)} | {o.case.how} | {o.rc == 0} | {o.identical} "
            f"| {recomputed} | {len(o.problems)} |"
        )
    kinds = Counter(o.case.how for o in outcomes)
    rows.append(
        f"\n{len(outcomes)} files damaged ({dict(kinds)}); reruns completed "
        f"{sum(o.rc == 0 for o in outcomes)}; identical checksums {sum(o.identical for o in outcomes)}; "
        f"cases with a problem {sum(bool(o.problems) for o in outcomes)}"
    )
    return "\n".join(rows)


@pytest.mark.slow
def test_damage_anything(tmp_path, api_url, finished, killed):
    seed = int(os.environ.get("CABI_DAMAGE_SEED", random.randrange(2**32)))
    print(f"\ndamage-anything: seed {seed} (CABI_DAMAGE_SEED={seed} repeats this choice)")
    rng = random.Random(seed)
    cases = random_cases(finished.root, rng)
    assert len(cases) >= 30
    outcomes = []
    for i, case in enumerate(cases):
        prepared = finished if case.source == "finished" else killed
        outcomes.append(check(case, prepared, finished, tmp_path / f"case{i}", api_url, rng))
    print(table(outcomes))
    failed = [f"{o.file} ({o.case.how}):\n  " + "\n  ".join(o.problems) for o in outcomes if o.problems]
    assert not failed, f"seed {seed}:\n" + "\n".join(failed)
