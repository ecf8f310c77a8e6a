"""Imagination at the paper's amounts for a 1M-transition dataset: wall time on this machine.

    .venv/bin/python benchmarks/imagination_throughput.py [--threads 2] [--rows 1000000] [--rounds R]

Builds paper-size models (two 7 x (4 x 400) ensembles with 5 elites, two 750 x 2 CVAEs; random
weights: the speed of a forward pass does not depend on what was learnt) for a hopper-shaped
dataset of ``--rows`` synthetic transitions, and runs ``imagine`` with the paper's settings
(60 000 start states per direction per round, horizons 3 + 3, k = 20 %, a 2M FIFO buffer).

The baseline is the authors' schedule: all 200 rounds, most of whose output the 2M FIFO then
discards. Ours runs only the rounds whose samples the FIFO keeps (``skip_discarded_rounds``), with
each elite evaluated only on the rows assigned to it. Both are timed per round in the same process
(``--rounds`` timed rounds of each, default all of ours and 3 of the baseline's, extrapolated to
200), and the kept buffers of the two are the same size. The target: <= 10 minutes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time

import numpy as np
import torch

from cabi_core.hardware import detect
from cabi_core.imagination import ImaginationConfig, ImaginationModels, imagine
from cabi_core.models.cvae import ConditionalVAE, CVAEConfig, RolloutPolicy
from cabi_core.models.dynamics import DynamicsConfig, DynamicsModel, GaussianEnsemble
from cabi_core.transitions import Transitions

OBS, ACT = 11, 3


def models(seed: int = 0) -> ImaginationModels:
    torch.manual_seed(seed)
    cfg = DynamicsConfig()
    elites = list(range(cfg.num_elites))

    def ensemble(direction: str) -> DynamicsModel:
        net = GaussianEnsemble(OBS + ACT, OBS + 1, cfg).eval()
        return DynamicsModel(direction, OBS, ACT, cfg, net, elites, [0.0] * cfg.ensemble_size)

    def policy(direction: str) -> RolloutPolicy:
        c = CVAEConfig()
        return RolloutPolicy(direction, c, ConditionalVAE(OBS, ACT, np.ones(ACT, np.float32), c).eval())

    return ImaginationModels(ensemble("forward"), ensemble("backward"), policy("forward"), policy("backward"))


def dataset(rows: int) -> Transitions:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((rows, OBS), dtype=np.float32)
    return Transitions(
        obs,
        rng.uniform(-1, 1, (rows, ACT)).astype(np.float32),
        rng.standard_normal(rows, dtype=np.float32),
        obs + 0.05 * rng.standard_normal((rows, OBS), dtype=np.float32),
        np.zeros(rows, np.float32),
    )


def timed(data: Transitions, m: ImaginationModels, config: ImaginationConfig) -> tuple[float, int, list[float]]:
    marks: list[float] = [time.perf_counter()]
    out = imagine(data, m, config, seed=0, progress=lambda done, total: marks.append(time.perf_counter()))
    per_round = [b - a for a, b in itertools.pairwise(marks)]
    return marks[-1] - marks[0], len(out), per_round


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--rounds", type=int, help="time only this many of our rounds (extrapolate the rest)")
    ap.add_argument("--baseline-rounds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data, m = dataset(args.rows), models()
    paper = ImaginationConfig()
    ours_rounds = paper.effective_rounds()
    timed_rounds = min(args.rounds or ours_rounds, ours_rounds)
    # ours: the rounds the FIFO keeps (capacity shrunk with the rounds when only some are timed)
    ours_cfg = (
        paper.model_copy(update={"capacity": paper.yield_per_round() * timed_rounds})
        if timed_rounds < ours_rounds
        else paper
    )
    ours_s, kept, ours_per_round = timed(data, m, ours_cfg)
    ours_total = statistics.median(ours_per_round) * ours_rounds if timed_rounds < ours_rounds else ours_s
    # baseline: every round runs; timed on a few and extrapolated to all 200
    base_cfg = paper.model_copy(update={"skip_discarded_rounds": False, "rounds": args.baseline_rounds})
    _, _, base_per_round = timed(data, m, base_cfg)
    base_total = statistics.median(base_per_round) * paper.rounds
    print(f"hardware: {detect().summary()}; torch threads {args.threads}; dataset {args.rows:,} rows")
    print(
        f"paper amounts: {paper.rollout_batch:,} starts x {len(paper.directions)} directions x horizon "
        f"{paper.forward_horizon}+{paper.backward_horizon}, k {paper.keep_percent:g} %, FIFO {paper.capacity:,}"
    )
    print(
        f"ours:     {ours_rounds} rounds (the ones the FIFO keeps), {statistics.median(ours_per_round):.1f} s/round "
        f"-> {ours_total / 60:.1f} min ({'measured' if timed_rounds == ours_rounds else 'extrapolated'}), "
        f"{kept:,} samples kept in the timed part"
    )
    print(
        f"baseline: {paper.rounds} rounds, {statistics.median(base_per_round):.1f} s/round -> "
        f"{base_total / 60:.1f} min (extrapolated from {args.baseline_rounds})"
    )
    print(f"speed-up {base_total / ours_total:.1f}x; target <= 10 min: {'met' if ours_total <= 600 else 'NOT met'}")
    print(
        json.dumps(
            {
                "ours_s": ours_total,
                "baseline_s": base_total,
                "rounds": ours_rounds,
                "s_per_round": statistics.median(ours_per_round),
                "threads": args.threads,
                "hardware": detect().to_dict(),
            }
        )
    )


if __name__ == "__main__":
    main()
