"""The stage chain that fits a cell's models and imagines with them, shared by every flow that
has models: one cell (:mod:`flows.single`), the grid (through the cell flow) and the RiskWorld
study (:mod:`flows.riskworld`).

    dynamics-<d> → elites-<d> → cvae-<d>   for each direction d (forward, backward)
    imagine                                with every model fitted above (and, from the same
                                           rollout, the buffers of filters that share it)

Each stage is one Prefect task committing one Zarr group (:mod:`cabi_core.pipeline.layout`); its slot and
key hash its config, its seed and its input groups, so the seeds below are part of every model
group's identity.

The seed rule (:func:`model_seeds`): direction i (0 forward, 1 backward) of a cell with seed s
fits its dynamics ensemble (and selects its elites) with seed ``1000·s + 10·i`` and its CVAE with
``1000·s + 10·i + 1``. It is a plain formula rather than :func:`cabi_core.training.loop.derive_seed`
(a hash of the parts), because the formula's values are in the slot and key of every committed
model group: changing the rule would make every committed cell recompute its models, and change
their numbers. The RiskWorld study follows the same rule, so its seed s fits the same models
as a RiskWorld cell of seed s would at the same settings.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

from pydantic import BaseModel

from cabi_core.imagination import ImaginationConfig, shares_rollouts
from cabi_core.pipeline.layout import Committed, StageRef, stage_ref
from cabi_core.storage import store
from flows.transient import with_retries
from tasks.cell import fit_cvae_task, fit_dynamics_task, imagine_task, select_elites_task
from tasks.run_log import run_logger


def model_seeds(seed: int, index: int) -> tuple[int, int]:
    """The (dynamics and elites, CVAE) seeds of direction ``index`` for a run of seed ``seed``;
    see the module docstring for why it is this formula."""
    base = 1000 * seed + 10 * index
    return base, base + 1


StageRunner = Callable[..., Committed]  # (stage task, its ref, its other arguments) → the commit


def run_committed(stage_task: Callable[..., Any], ref: StageRef, *args: Any) -> Committed:
    """Run one stage; the token is read back from the store (the truth), not from Prefect's
    possibly cached return value. A stage whose orchestration call failed (the API busy or
    gone) is called again: its work is idempotent, see :mod:`flows.transient`."""
    with_retries(lambda: stage_task(ref, *args), what=f"stage {ref.stage}", log=run_logger())
    root = store.open_root(ref.store, mode="r")
    token = store.committed_token(root, ref.group, ref.key)
    if token is None:
        raise RuntimeError(f"stage {ref.stage} finished but {ref.store}/{ref.group} is not committed")
    return Committed(ref, token)


def fit_models(
    data: Committed,
    store_path: str,
    directions: Iterable[str],
    dynamics: BaseModel,
    cvae: BaseModel,
    max_action: list[float],
    seed: int,
    device: str = "cpu",
    run: StageRunner = run_committed,
) -> dict[str, Committed]:
    """Per direction: the dynamics ensemble, its elites and the rollout CVAE, committed in
    ``store_path`` and computed on ``device`` (a resolved device; no part of any key); returns
    them by stage name (``dynamics-forward``, ``elites-forward``, …). ``run`` runs each stage
    (another runner only reads the store: :mod:`flows.grid.committed`)."""
    models: dict[str, Committed] = {}
    for i, d in enumerate(directions):
        dyn_seed, cvae_seed = model_seeds(seed, i)
        dyn = run(
            fit_dynamics_task,
            stage_ref(f"dynamics-{d}", store_path, {"config": dynamics, "seed": dyn_seed}, {"data": data}),
            data.ref,
            d,
            dynamics.model_dump(),
            dyn_seed,
            device,
        )
        elites = run(
            select_elites_task,
            stage_ref(f"elites-{d}", store_path, {"seed": dyn_seed}, {"data": data, "dynamics": dyn}),
            data.ref,
            dyn.ref,
            dyn_seed,
            device,
        )
        model = run(
            fit_cvae_task,
            stage_ref(f"cvae-{d}", store_path, {"config": cvae, "seed": cvae_seed}, {"data": data}),
            data.ref,
            d,
            max_action,
            cvae.model_dump(),
            cvae_seed,
            device,
        )
        models.update({f"dynamics-{d}": dyn, f"elites-{d}": elites, f"cvae-{d}": model})
    return models


def imagine(
    data: Committed,
    models: dict[str, Committed],
    store_path: str,
    config: ImaginationConfig,
    seed: int,
    device: str = "cpu",
    also: Sequence[ImaginationConfig] = (),
    run: StageRunner = run_committed,
) -> Committed:
    """The imagined buffer of ``config`` from the fitted ``models``, committed in ``store_path``
    and rolled out on ``device``. Those of ``also`` that share its rollouts (other k values, BOMI,
    EV-k) and are not committed yet come from the same rollout, each in the group its own stage
    would use, so rolling out once serves every filter of a dataset and seed."""
    siblings = [c for c in dict.fromkeys(also) if c != config and shares_rollouts(config, c)]
    inputs = {"data": data, **models}
    return run(
        imagine_task,
        imagine_ref(store_path, config, seed, inputs),
        data.ref,
        {k: v.ref for k, v in models.items()},
        config.model_dump(mode="json"),
        seed,
        device,
        [{"ref": imagine_ref(store_path, c, seed, inputs), "config": c.model_dump(mode="json")} for c in siblings],
    )


def imagine_ref(store_path: str, config: ImaginationConfig, seed: int, inputs: dict[str, Committed]) -> StageRef:
    """Where the imagine stage of ``config`` lives and what key says it is done."""
    return stage_ref("imagine", store_path, {"config": config, "seed": seed}, inputs)
