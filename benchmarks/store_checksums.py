"""Run a fixed set of quick cells through the command line and record what they commit.

    python benchmarks/store_checksums.py run --root BEFORE_ROOT --out before.json
    python benchmarks/store_checksums.py scan --root BEFORE_ROOT --out before.json
    python benchmarks/store_checksums.py compare before.json after.json

A refactor that claims "behaviour unchanged" must leave every committed group of the same cells
at the same path (its slot hashes stage, stage version, config and input groups), fed by the
same input groups, with the same array checksums. ``run``
drives the public command lines (``flows.single``, ``flows.grid``) on the generated RiskWorld
data with tiny budgets: each base learner, the plain learner and CABI/BOMI, single seeds and
stacked seeds, so every stage of the pipeline and both training layouts commit at least once.
``scan`` records a store that already exists. ``compare`` prints each group that differs
(missing, other inputs, other arrays) and exits 1 if any does. Tokens (and so the keys, which
hash the inputs' tokens) and timings are run-specific and are not compared.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "--set",
    "dynamics.epochs=3",
    "--set",
    "cvae.max_steps=200",
    "--set",
    "train.steps=300",
    "--set",
    "train.eval_every=150",
]
SINGLE_CELLS = [
    ["--task", "riskworld-random", "--base", "td3_bc", "--method", "cabi", "--seed", "0"],
    ["--task", "riskworld-random", "--base", "iql", "--method", "bomi", "--seed", "0"],
    ["--task", "riskworld-random", "--base", "bcq", "--method", "none", "--seed", "1"],
]
GRID = [
    "--datasets",
    "riskworld-random",
    "--seeds",
    "2",
    "3",
    "--methods",
    "cabi",
    "--base",
    "td3_bc",
    "--seed-layout",
    "stacked",
]


def _env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "CABI_ROOT")}
    env.update(
        HOME=str(home),
        CABI_DOWNLOAD="0",
        OMP_NUM_THREADS="1",
        PREFECT_HOME=str(home / "prefect"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
    )
    return env


def _run(module: str, args: list[str], env: dict[str, str]) -> None:
    cmd = [sys.executable, "-m", module, *args]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr[-4000:]}")


def committed_groups(root: Path) -> dict[str, dict[str, Any]]:
    """Every committed group under ``root``: its stage key and array checksums, by relative path."""
    found: dict[str, dict[str, Any]] = {}
    for attrs_file in sorted(root.rglob(".zattrs")) + sorted(root.rglob("zarr.json")):
        try:
            attrs = json.loads(attrs_file.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        attrs = attrs.get("attributes", attrs)
        if "checksums" not in attrs or "key" not in attrs:
            continue
        rel = str(attrs_file.parent.relative_to(root))
        found[rel] = {
            "stage": attrs.get("stage"),
            "token": attrs.get("token"),
            "inputs": dict(attrs.get("inputs") or {}),
            "checksums": attrs["checksums"],
        }
    return _resolve_inputs(found)


def _resolve_inputs(groups: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Name each input by the group that holds its token: tokens are drawn afresh at every commit,
    so two runs agree on which groups feed which, never on the tokens themselves. A group's path
    already hashes its stage, stage version, config and input groups (the slot)."""
    by_token = {g["token"]: name for name, g in groups.items() if g.get("token")}
    for g in groups.values():
        g["inputs"] = {slot: by_token.get(token, "(outside the store)") for slot, token in g["inputs"].items()}
        g.pop("token", None)
    return groups


def scan(root: Path, out: Path) -> None:
    groups = committed_groups(root)
    out.write_text(json.dumps(groups, indent=1, sort_keys=True))
    print(f"{len(groups)} committed groups under {root} → {out}")


def run(root: Path, out: Path) -> None:
    with tempfile.TemporaryDirectory() as home:
        env = _env(Path(home))
        for cell in SINGLE_CELLS:
            _run("flows.single", [*cell, "--preset", "quick", "--root", str(root), *TINY], env)
        _run("flows.grid", [*GRID, "--preset", "quick", "--root", str(root)], env)
    scan(root, out)


def compare(a: Path, b: Path) -> int:
    before, after = json.loads(a.read_text()), json.loads(b.read_text())
    problems = []
    for name in sorted(set(before) | set(after)):
        x, y = before.get(name), after.get(name)
        if x is None or y is None:
            problems.append(f"{name}: only in {'after' if x is None else 'before'}")
        elif x["inputs"] != y["inputs"]:
            problems.append(f"{name}: fed by other groups ({x['inputs']} vs {y['inputs']})")
        elif x["checksums"] != y["checksums"]:
            names = sorted(
                k for k in set(x["checksums"]) | set(y["checksums"]) if x["checksums"].get(k) != y["checksums"].get(k)
            )
            problems.append(f"{name}: arrays differ: {', '.join(names)}")
    for line in problems:
        print(line)
    print(f"{len(before)} groups before, {len(after)} after, {len(problems)} differ")
    return 1 if problems else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--root", type=Path, required=True, help="an empty folder for the store")
    r.add_argument("--out", type=Path, required=True)
    s = sub.add_parser("scan")
    s.add_argument("--root", type=Path, required=True)
    s.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    a = p.parse_args(argv)
    if a.command == "run":
        if a.root.exists() and any(a.root.iterdir()):
            p.error(f"--root {a.root} is not empty")
        run(a.root, a.out)
        return 0
    if a.command == "scan":
        scan(a.root, a.out)
        return 0
    return compare(a.before, a.after)


if __name__ == "__main__":
    sys.exit(main())
