"""The two dynamics loss forms side by side on real data, at the paper's ensemble size.

    python benchmarks/dynamics_loss.py --data hopper-medium.hdf5 --task hopper-medium [--epochs 20]
    python benchmarks/dynamics_loss.py --data door-v0_demos_clipped.hdf5 --task door-human --epochs 80

``authors`` (the default) averages the Gaussian NLL over members, rows and dimensions and puts
Adam's coupled L2 on every parameter; ``summed`` sums the NLL over members and dimensions and
decays the weight matrices only. For each form and direction the real ``fit_dynamics`` runs from
the same seed, and the script prints:

- the elites' mean best hold-out MSE (the quantity elites are chosen by);
- the learned log-std bounds, averaged over dimensions (max and min), and the mean predicted
  log-std of the elites on the hold-out (how much noise the rollouts will sample);
- where the observation determines the simulator state (MuJoCo), the one-step error of the
  model's *samples* against the true simulator, as imagination draws them: step 1 from the
  hold-out's (s, a), and step 2 from the generated states with the hold-out's actions shuffled
  (states the data never visited). Backward samples are checked in forward time: the simulator
  is stepped from the generated s with a and compared with the s' it should reach.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pandas as pd
import torch

from cabi_core.datasets import load_file
from cabi_core.datasets.registry import get_spec
from cabi_core.hardware import detect
from cabi_core.models.dynamics import DynamicsConfig, DynamicsModel, fit_dynamics, split_holdout
from cabi_core.reporting.tables import true_step_for
from cabi_core.transitions import Transitions

FORMS = ("authors", "summed")


def sample_states(model: DynamicsModel, anchor: np.ndarray, actions: np.ndarray, seed: int) -> np.ndarray:
    """One Gaussian sample per row from a uniformly drawn elite, as the rollouts draw them."""
    gen = torch.Generator().manual_seed(seed)
    pos = torch.randint(model.num_elites, (len(anchor),), generator=gen)
    other, _ = model.sample(torch.as_tensor(anchor), torch.as_tensor(actions), pos, generator=gen)
    return other.numpy()


def true_errors(model: DynamicsModel, hold: Transitions, step, seed: int) -> dict[str, float]:
    """Mean ||true - predicted|| of sampled states at the hold-out's states and one step beyond."""
    forward = model.direction == "forward"
    anchor = hold.observations if forward else hold.next_observations
    rng = np.random.default_rng(seed)
    out, actions = {}, hold.actions
    for i in (1, 2):
        generated = sample_states(model, anchor, actions, seed + i)
        if forward:
            true_next, _, _ = step(anchor, actions)
            err = np.linalg.norm(generated - true_next, axis=-1)
        else:
            reached, _, _ = step(generated, actions)
            err = np.linalg.norm(reached - anchor, axis=-1)
        out[f"true_error_step{i}"] = float(np.mean(err))
        anchor, actions = generated, actions[rng.permutation(len(actions))]
    return out


def measure(data: Transitions, direction: str, form: str, epochs: int, step, seed: int) -> dict[str, float]:
    cfg = DynamicsConfig(epochs=epochs, loss_form=form)
    model, report = fit_dynamics(data, direction, cfg, seed=seed)
    _, hold = split_holdout(data, cfg, seed)  # the split fit_dynamics held out (same seed)
    elites = report.elites
    x = torch.as_tensor(
        np.concatenate([hold.observations if direction == "forward" else hold.next_observations, hold.actions], -1)
    )
    with torch.no_grad():
        logstd = torch.stack([model.network.forward_member(x, m)[1] for m in elites])
    row = {
        "seed": seed,
        "direction": direction,
        "loss_form": form,
        "elite_holdout_mse": float(np.mean([report.best_holdout_mse[m] for m in elites])),
        "max_logstd": float(model.network.max_logstd.detach().mean()),
        "min_logstd": float(model.network.min_logstd.detach().mean()),
        "predicted_logstd": float(logstd.mean()),
        "seconds": round(report.seconds, 1),
        "precision": report.precision,
    }
    if step is not None:
        row.update(true_errors(model, hold, step, seed=seed + 1))
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a D4RL-layout HDF5 file")
    p.add_argument("--task", required=True, help="its dataset name, e.g. hopper-medium, door-human")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="fit seeds (split, init, batches)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    spec = get_spec(a.task)
    data = load_file(spec, a.data).transitions
    step = true_step_for(spec.name)
    print(
        f"{spec.name}: {len(data):,} transitions, 7 x (4 x 400) ensembles, {a.epochs} epochs; {detect().summary()}",
        flush=True,
    )
    rows = []
    for seed in a.seeds:
        for direction in ("forward", "backward"):
            for form in FORMS:
                rows.append(measure(data, direction, form, a.epochs, step, seed))
                print(json.dumps(rows[-1]), flush=True)
    frame = pd.DataFrame(rows).drop(columns=["precision"])
    table = frame.groupby(["direction", "loss_form"], sort=False).mean(numeric_only=True).drop(columns=["seed"])
    print(f"\nmeans over seeds {a.seeds}:\n" + table.to_string(float_format=lambda v: f"{v:.4g}"))
    print(
        json.dumps(
            {"task": spec.name, "rows": len(data), "epochs": a.epochs, "hardware": detect().summary(), "results": rows}
        )
    )


if __name__ == "__main__":
    main()
