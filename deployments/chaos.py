"""Chaos soak: a dispatch grid on the PostgreSQL stack with two workers, while a driver kills
workers, restarts the server and crashes the database, compared with the same grid undisturbed.

    python -m deployments.chaos [--seeds 12] [--kills 10] [--server-restarts 2] [--database-crashes 1]
                                [--gap 10 40] [--seed 0] [--out FILE]

The grid: riskworld-random × seeds × {cabi, none} (24 quick cells at 12 seeds, tiny budgets). It
runs twice, each time on a fresh stack (``--database postgres``, 2 workers) and root:

1. undisturbed, for the reference: every committed group's key and checksums;
2. disturbed: at random gaps (``--gap`` seconds, from ``--seed``) the driver SIGKILLs a random
   worker with its flow-run processes and starts it again, SIGKILLs the server and starts it
   again, and stops PostgreSQL with ``pg_ctl stop -m immediate`` (a crash) and starts it again,
   in a random order. A grid run whose own process was killed ends Crashed and is triggered
   again (it adopts the cell runs it left); after the last disturbance the grid is left to end.

Before each disturbance the driver notes the commit token of every committed group; a group
whose token later changes was committed twice (its stage computed again). At the end it checks:
the grid Completed; every group of the reference exists with the same key and checksums (and
its arrays still match them); no token changed; no flow run is left Pending or Running, and every
Crashed cell run was replaced by a Completed run of the same cell. Prints one JSON report (the
counts, both wall times) and exits 1 if a check failed. ``tests/test_chaos.py`` runs a short
version under the ``slow`` marker.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zarr

from cabi_core.storage import store
from deployments import postgres, stack
from deployments.soak import flow_run_id, flow_run_states, prefect_command

TINY = {"dynamics": {"epochs": 3}, "cvae": {"max_steps": 200}, "train": {"steps": 300, "eval_every": 150}}
UNFINISHED = {"Pending", "Running", "Scheduled", "Late", "AwaitingRetry", "Retrying"}


def grid_parameters(seeds: int, root: Path) -> list[str]:
    params = {
        "datasets": ["riskworld-random"],
        "seeds": list(range(seeds)),
        "methods": ["cabi", "none"],
        "preset": "quick",
        "overrides": TINY,
        "mode": "dispatch",
        "root": str(root),
        # a run a killed worker left Submitting is given up after this (the default's 600 s only
        # lengthens the soak: the rule is the same)
        "stuck_seconds": 180,
    }
    return [arg for name, value in params.items() for arg in ("--param", f"{name}={json.dumps(value)}")]


def committed(root: Path) -> dict[str, dict[str, Any]]:
    """Every committed stage group under ``root``: its path → key, token and checksums."""
    out: dict[str, dict[str, Any]] = {}
    for path in sorted(root.glob("*/*.zarr")):
        try:
            group = zarr.open_group(str(path), mode="r")
            families = sorted(group.group_keys())
        except Exception:  # a store being created this moment
            continue
        for family in families:
            if family in ("results",):  # a cell's record, rewritten by design when its cell is reported again
                continue
            for name in sorted(group[family].group_keys()):
                attrs = dict(group[family][name].attrs)
                if attrs.get("complete"):
                    where = f"{path.relative_to(root)}/{family}/{name}"
                    out[where] = {k: attrs.get(k) for k in ("key", "token", "checksums")}
    return out


class Driver:
    """One stack, its grid run (triggered again while it ends Crashed) and the disturbances."""

    def __init__(self, state: Path, root: Path, seeds: int) -> None:
        self.state, self.root, self.seeds = state, root, seeds
        self.record = stack.up(state, port=None, workers=2, database="postgres")
        self.api_url = self.record["api_url"]
        self.grid_runs: list[str] = []
        self.seen: dict[str, str] = {}  # group → the token first seen committed
        self.counts: Counter[str] = Counter()

    def trigger(self) -> None:
        out = prefect_command(
            self.state, self.api_url, "deployment", "run", "cabi/full-grid", *grid_parameters(self.seeds, self.root)
        )
        if out.returncode != 0:
            raise RuntimeError(out.stdout + out.stderr)
        self.grid_runs.append(flow_run_id(out.stdout))

    def grid_state(self) -> str | None:
        try:
            return flow_run_states(self.api_url).get(self.grid_runs[-1], [None, None])[1]
        except RuntimeError:  # the server down or busy: unknown for now
            return None

    def note_tokens(self) -> None:
        for group, attrs in committed(self.root).items():
            self.seen.setdefault(group, attrs["token"])

    def disturb(self, what: str, rng: random.Random) -> None:
        self.note_tokens()
        pids = stack.read_stack(self.state)["pids"]
        if what == "worker":
            name = rng.choice(sorted(n for n in pids if n.startswith("worker-")))
            stack.kill_tree(int(pids[name]), signal.SIGKILL)
            time.sleep(2)
            stack.restart(self.state, name)
        elif what == "server":
            stack.kill_tree(int(pids["server"]), signal.SIGKILL)
            time.sleep(3)
            stack.restart(self.state, "server")
        else:
            postgres.stop(self.state, "immediate")
            time.sleep(5)
            stack.restart(self.state, "postgres")
        self.counts[what] += 1

    def keep_going(self, attempts: int) -> str | None:
        """Trigger the grid again if its run ended without completing; its state otherwise."""
        final = self.grid_state()
        if final in ("Crashed", "Failed", "Cancelled") and len(self.grid_runs) < attempts:
            self.trigger()
            return None
        return final

    def close(self) -> dict[str, Any]:
        states = flow_run_states(self.api_url)
        stack.down(self.state)
        postgres.remove(self.state)
        return states


def run_grid(
    state: Path, root: Path, seeds: int, events: list[str], gap: tuple[float, float], rng: random.Random, attempts: int
) -> dict[str, Any]:
    driver = Driver(state, root, seeds)
    started = time.monotonic()
    try:
        driver.trigger()
        for what in events:
            time.sleep(rng.uniform(*gap))
            driver.keep_going(attempts)
            driver.disturb(what, rng)
        final = None
        while final != "Completed":
            time.sleep(5)
            final = driver.keep_going(attempts)
            if final in ("Crashed", "Failed", "Cancelled"):  # out of attempts
                break
        driver.note_tokens()
    finally:
        states = driver.close()
    return {
        "final": final,
        "wall_seconds": round(time.monotonic() - started, 1),
        "grid_runs": len(driver.grid_runs),
        "grid_run_ids": driver.grid_runs,
        "disturbances": dict(driver.counts),
        "seen": driver.seen,
        "states": states,
    }


def compare(reference: dict[str, dict], disturbed: dict[str, dict], seen: dict[str, str], root: Path) -> dict[str, Any]:
    """Groups identical to the reference, groups missing or different, tokens that changed."""
    same = [g for g, a in reference.items() if g in disturbed and disturbed[g]["checksums"] == a["checksums"]]
    different = sorted(g for g in reference if g in disturbed and g not in same)
    intact = sum(
        store.verify_checksums(zarr.open_group(str(root / g), mode="r"), disturbed[g]["checksums"]) is None
        for g in disturbed
    )
    return {
        "groups_in_reference": len(reference),
        "groups_identical": len(same),
        "groups_missing": sorted(set(reference) - set(disturbed)),
        "groups_different": different,
        "groups_intact_on_disk": intact,
        "stages_recomputed_after_commit": sorted(g for g, t in seen.items() if disturbed.get(g, {}).get("token") != t),
    }


def run_states(states: dict[str, list], grid_runs: list[str]) -> dict[str, Any]:
    """Flow runs left unfinished; Crashed cell runs without a Completed run of the same cell; the
    grid runs the driver triggered (each one after the last ended without completing)."""
    by_name: dict[str, list[str]] = {}
    for run_id, (name, state) in states.items():
        if run_id not in grid_runs:  # a grid run killed before it named itself has a random name
            by_name.setdefault(name, []).append(state)
    return {
        "flow_runs": len(states),
        "left_unfinished": sorted(n for n, s in states.values() if s in UNFINISHED),
        "crashed": sum(s == "Crashed" for _, s in states.values()),
        "crashed_not_replaced": sorted(n for n, s in by_name.items() if "Crashed" in s and "Completed" not in s),
        "grid_run_states": [states.get(run_id, [None, None])[1] for run_id in grid_runs],
    }


def chaos(args: argparse.Namespace) -> dict[str, Any]:
    rng = random.Random(args.seed)
    events = ["worker"] * args.kills + ["server"] * args.server_restarts + ["database"] * args.database_crashes
    rng.shuffle(events)
    base = Path(args.workdir or tempfile.mkdtemp(prefix="cabi-chaos-"))
    calm_root, wild_root = base / "calm-root", base / "wild-root"
    calm = run_grid(base / "calm-state", calm_root, args.seeds, [], tuple(args.gap), rng, args.attempts)
    wild = run_grid(base / "wild-state", wild_root, args.seeds, events, tuple(args.gap), rng, args.attempts)
    groups = compare(committed(calm_root), committed(wild_root), wild["seen"], wild_root)
    runs = run_states(wild["states"], wild["grid_run_ids"])
    report = {
        "cells": args.seeds * 2,
        "undisturbed": {"final": calm["final"], "wall_seconds": calm["wall_seconds"]},
        "disturbed": {k: wild[k] for k in ("final", "wall_seconds", "grid_runs", "disturbances")},
        **groups,
        **runs,
        "seed": args.seed,
        "workdir": str(base),
    }
    report["passed"] = (
        calm["final"] == wild["final"] == "Completed"
        and groups["groups_identical"] == groups["groups_in_reference"] > 0
        and groups["groups_intact_on_disk"] == len(committed(wild_root))
        and not groups["stages_recomputed_after_commit"]
        and not runs["left_unfinished"]
        and not runs["crashed_not_replaced"]
    )
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deployments.chaos", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=12, help="seeds of the grid (cells: twice this)")
    p.add_argument("--kills", type=int, default=10, help="worker SIGKILLs")
    p.add_argument("--server-restarts", type=int, default=2)
    p.add_argument("--database-crashes", type=int, default=1)
    p.add_argument("--gap", type=float, nargs=2, default=[10.0, 40.0], metavar=("MIN", "MAX"))
    p.add_argument("--attempts", type=int, default=10, help="grid runs at most (a killed grid run is triggered again)")
    p.add_argument("--seed", type=int, default=0, help="the driver's random choices")
    p.add_argument("--workdir", help="where both roots and stacks go (default: a new temporary folder)")
    p.add_argument("--out", help="also write the report here")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    report = chaos(a)
    text = json.dumps(report, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
