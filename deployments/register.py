"""The project's deployments, the process work pool and the zombie-run automation.

    python -m deployments.register [--pool cabi] [--source DIR]     # against $PREFECT_API_URL

Deployments of flow ``cabi`` (the grid): ``full-grid``, ``study``, ``smoke``, ``k-sweep``, ``eta-grid``,
``ablation``, ``riskworld``; and ``cabi-cell/cell``, the one-cell flow that dispatch mode runs once
per cell (``cabi-seeds/seeds`` once per group of seeds with ``seed_layout=stacked``). Each deployment's code is this checkout (``--source``): a worker runs it from that
folder, so every machine with a worker needs the checkout at the same path (the compose stack
mounts it at /app).
"""

from __future__ import annotations

import argparse
import sys
from datetime import timedelta
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
POOL = "cabi"
ZOMBIE_AUTOMATION = "cabi-crash-zombie-flow-runs"
MUJOCO_RANDOM_MEDIUM = [f"{t}-{k}" for t in ("halfcheetah", "hopper", "walker2d") for k in ("random", "medium")]
MUJOCO_MEDIUM = ["halfcheetah-medium", "hopper-medium", "walker2d-medium"]
SEEDS = [0, 1, 2, 3, 4]
# Where the paper reports a clear CABI gain and we have data: door-human is D4RL's own file
# (IQL, Table 11: 3.3 -> 11.5); the random MuJoCo sets are rebuilt (TD3_BC, Table 14:
# 10.2 -> 15.1 and 1.4 -> 6.4). Three sets keep the study near 2 hours on 2 cores.
STUDY_DATASETS = ["door-human", "halfcheetah-random", "walker2d-random"]

#: deployment name → (description, grid parameters); every one validates as GridParams
GRID_DEPLOYMENTS: dict[str, tuple[str, dict[str, Any]]] = {
    "full-grid": ("All 27 datasets x seeds 0-4 at the paper's settings (Table 7 horizons and eta).",
                  {"datasets": ["paper"], "seeds": SEEDS, "preset": "paper"}),
    "study": ("CABI against its base learner alone, seeds 0-4, at the study preset: door-human with IQL, "
              "rebuilt halfcheetah-random and walker2d-random with TD3_BC.",
              {"datasets": STUDY_DATASETS, "seeds": SEEDS, "preset": "study", "methods": ["none", "cabi"],
               "learners": {"door-human": "iql"}, "seed_layout": "stacked", "seed_precision": "bf16"}),
    "smoke": ("Two small datasets at the quick preset: a check that the stack works, in minutes.",
              {"datasets": ["riskworld-random", "door-human"], "seeds": [0], "preset": "quick"}),
    "k-sweep": ("Table 6: k in {0, 10, 20, 50, 100} on the random and medium MuJoCo datasets.",
                {"datasets": MUJOCO_RANDOM_MEDIUM, "seeds": SEEDS, "k": [0, 10, 20, 50, 100]}),
    "eta-grid": ("The real-ratio grid eta in {0.1, 0.3, 0.5, 0.7, 0.9} on the medium MuJoCo datasets.",
                 {"datasets": MUJOCO_MEDIUM, "seeds": SEEDS, "eta": [0.1, 0.3, 0.5, 0.7, 0.9]}),
    "ablation": ("Forward / reverse / BOMI / EV-20 / CABI imagination on the medium MuJoCo datasets.",
                 {"datasets": MUJOCO_MEDIUM, "seeds": SEEDS,
                  "methods": ["forward", "reverse", "bomi", "ev20", "cabi"]}),
    "riskworld": ("The RiskWorld toy (appendix A): every imagination method, seeds 0-4, plus TD3_BC.",
                  {"datasets": ["riskworld-random"], "seeds": SEEDS,
                   "methods": ["forward", "reverse", "bomi", "ev20", "cabi"]}),
}


def deployment_specs() -> list[dict[str, Any]]:
    """(flow entrypoint, name, parameters, description) of every deployment, validated."""
    from flows.grid import GridParams

    specs = []
    for name, (description, params) in GRID_DEPLOYMENTS.items():
        GridParams.model_validate(params)
        specs.append({"entrypoint": "flows/grid.py:grid_flow", "name": name, "description": description,
                      "parameters": params, "tags": ["cabi", "grid"]})
    specs.append({"entrypoint": "flows/single.py:cell_flow", "name": "cell", "parameters": {},
                  "description": "One cell; the unit that dispatch mode runs on any worker.",
                  "tags": ["cabi", "cell"]})
    specs.append({"entrypoint": "flows/single.py:seeds_flow", "name": "seeds", "parameters": {},
                  "description": "Cells that differ only in their seed, agents trained together (seed_layout=stacked).",
                  "tags": ["cabi", "cell"]})
    return specs


def ensure_pool(name: str = POOL, concurrency: int | None = None) -> None:
    """Create the process work pool if it is missing."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate
    from prefect.exceptions import ObjectAlreadyExists

    with get_client(sync_client=True) as client:
        try:
            client.create_work_pool(WorkPoolCreate(name=name, type="process", concurrency_limit=concurrency))
        except ObjectAlreadyExists:
            pass


def register(pool: str = POOL, source: Path = REPO) -> list[str]:
    """Create or update every deployment on ``pool``; returns 'flow/deployment' names."""
    from prefect import flow as prefect_flow

    names = []
    for spec in deployment_specs():
        loaded = prefect_flow.from_source(source=str(source), entrypoint=spec["entrypoint"])
        loaded.deploy(name=spec["name"], work_pool_name=pool, parameters=spec["parameters"],
                      description=spec["description"], tags=spec["tags"], build=False, push=False,
                      print_next_steps=False)
        names.append(f"{loaded.name}/{spec['name']}")
    return names


def ensure_zombie_automation(after_seconds: int = 120) -> None:
    """Mark a flow run Crashed when its heartbeats stop (a killed worker or machine).

    Needs heartbeats from the runs: workers run with PREFECT_FLOWS_HEARTBEAT_FREQUENCY=30.
    """
    from prefect.automations import Automation, ChangeFlowRunState, EventTrigger, Posture
    from prefect.client.schemas.objects import StateType

    try:
        Automation.read(name=ZOMBIE_AUTOMATION)
        return
    except ValueError:
        pass
    Automation(
        name=ZOMBIE_AUTOMATION,
        description="A running flow run without a heartbeat for two minutes has lost its process.",
        trigger=EventTrigger(
            match={"prefect.resource.id": "prefect.flow-run.*"},
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", "prefect.flow-run.Completed", "prefect.flow-run.Failed",
                    "prefect.flow-run.Cancelled", "prefect.flow-run.Crashed"},
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=timedelta(seconds=after_seconds),
        ),
        actions=[ChangeFlowRunState(state=StateType.CRASHED,
                                    message=f"no heartbeat for {after_seconds} s: the run's process is gone")],
    ).create()


def setup(pool: str = POOL, source: Path = REPO) -> list[str]:
    """Pool, automation and deployments: everything a fresh server needs."""
    ensure_pool(pool)
    ensure_zombie_automation()
    return register(pool, source)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.register", description=__doc__.split("\n\n")[0])
    p.add_argument("--pool", default=POOL)
    p.add_argument("--source", type=Path, default=REPO, help="the checkout the workers run")
    a = p.parse_args(argv)
    for name in setup(a.pool, a.source.resolve()):
        print(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
