"""How long to train the CVAE rollout policies: held-out reconstruction against gradient steps.

    python benchmarks/cvae_length.py [--max-steps 20000] [--door door-v0_demos_clipped.hdf5]

The authors' code trains each CVAE for 200 steps of batch 256. This script trains the paper's
architecture (2 x 750 ReLU, latent 2|A|, MSE + 0.5 KL) without early stopping and prints the
held-out reconstruction MSE and loss at a ladder of step counts, on RiskWorld-random and, when the
file is there, the real door-human demos. Its output is what ``CVAEConfig``'s defaults
(``max_steps``, ``eval_every``, ``patience``) were chosen from.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np
import torch

from cabi_core.datasets.errors import DatasetNotFoundError
from cabi_core.datasets.locate import locate
from cabi_core.datasets.registry import get_spec
from cabi_core.datasets.riskworld import collect_random_dataset
from cabi_core.models.cvae import CVAEConfig, fit_rollout_policy
from cabi_core.transitions import Transitions

LADDER = [100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000]


def door_transitions(path: Path) -> Transitions:
    """qlearning-style pairs from a D4RL HDF5 file (timeout rows and the last row dropped)."""
    with h5py.File(path, "r") as f:
        obs, act = f["observations"][:], f["actions"][:]
        rew, term, tout = f["rewards"][:].ravel(), f["terminals"][:].ravel(), f["timeouts"][:].ravel()
    keep = ~tout[:-1].astype(bool)
    return Transitions(obs[:-1][keep], act[:-1][keep], rew[:-1][keep], obs[1:][keep], term[:-1][keep])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-steps", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--door",
        type=Path,
        default=None,
        help="door-human's D4RL file (default: found as every command finds it, e.g. in $CABI_DATASET_DIR)",
    )
    parser.add_argument("--sets", default="riskworld-random,door-human", help="comma-separated")
    parser.add_argument("--directions", default="forward,backward", help="comma-separated")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    wanted = args.sets.split(",")
    sets = {}
    if "riskworld-random" in wanted:
        sets["riskworld-random"] = (collect_random_dataset(10_000, seed=0), 0.5)
    if "door-human" in wanted:
        try:
            door = args.door or locate(get_spec("door-human"), download=False).path
            sets["door-human"] = (door_transitions(door), 1.0)
        except DatasetNotFoundError as err:
            print(f"door-human left out: {str(err).splitlines()[0]}")
    ladder = [s for s in LADDER if s <= args.max_steps]
    for name, (data, max_action) in sets.items():
        for direction in args.directions.split(","):
            cfg = CVAEConfig(max_steps=args.max_steps, eval_every=100, patience=None)
            _, report = fit_rollout_policy(data, direction, max_action, cfg, seed=0)
            by_step = dict(
                zip(report.eval_steps, zip(report.holdout_recon, report.holdout_loss, strict=False), strict=False)
            )
            print(
                f"\n{name} {direction} ({len(data)} transitions, act dim {data.act_dim}); "
                f"best held-out loss at step {report.best_step}; {report.seconds:.0f} s"
            )
            print(f"{'steps':>8}{'recon MSE':>12}{'loss':>10}{'recon / best':>14}")
            best_recon = min(report.holdout_recon)
            for s in ladder:
                recon, loss = by_step[s]
                print(f"{s:>8}{recon:>12.5f}{loss:>10.5f}{recon / best_recon:>14.2f}")
            # Where would early stopping with the default patience have stopped?
            default = CVAEConfig()
            stop = _early_stop_step(report.eval_steps, report.holdout_loss, default)
            print(
                f"default early stopping (eval every {default.eval_every}, patience {default.patience}, "
                f"min improvement {default.min_rel_improvement:.1%}) stops at step {stop}"
            )


def _early_stop_step(steps: list[int], losses: list[float], cfg: CVAEConfig) -> int:
    """Replays ``fit_rollout_policy``'s stopping rule on a recorded curve."""
    best, stale = np.inf, 0
    for s, loss in zip(steps, losses, strict=False):
        if s % cfg.eval_every:
            continue
        stale = 0 if loss < best * (1 - cfg.min_rel_improvement) else stale + 1
        best = min(best, loss)
        if stale >= cfg.patience:
            return s
    return steps[-1]


if __name__ == "__main__":
    main()
