"""Ensemble training throughput at the paper's size, with an accuracy guard.

    python benchmarks/ensemble_throughput.py [--threads 2] [--steps 400] [--repeats 3]
    python benchmarks/ensemble_throughput.py --guard-data hopper-medium.hdf5 [--guard-epochs 20]

Compares ways to run one training step of a 7 x (4 x 400) Swish ensemble on a batch of 256 per
member, hopper-sized (11 + 3 inputs, 11 + 1 outputs), each with ``fit_dynamics``'s own optimiser
(Adam with coupled L2) and loss:

- loop / fp32:    each member's matmuls one after another (addmm per member)
- batched / fp32: all members in one batched matmul per layer (what ``fit_dynamics`` uses)
- loop / bf16 and batched / bf16: the same under bf16 autocast (AMX where the CPU has it)
- batched / fp32+fused and batched / bf16+fused: with Adam's fused kernel (``fused_adam``)

It prints the median samples/s of each (samples = members x batch), the ratio against
loop / fp32, and the hold-out MSE after the same number of steps from the same initial weights
on the same batches, so a speed-up is never bought with accuracy. The data come from a fixed
random nonlinear teacher system of hopper's size (no dataset download needed).

``--guard-data FILE`` adds the guard on real data: the real ``fit_dynamics`` at the paper's size on
that D4RL-layout file (e.g. a rebuilt hopper-medium), forward direction, for ``--guard-epochs``
epochs in fp32 and in bf16 from the same seed, and the elites' mean best hold-out MSE of each
(the guard: bf16 within 2 % of fp32).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from contextlib import nullcontext
from pathlib import Path

import torch

from cabi_core.models.dynamics import DynamicsConfig, GaussianEnsemble, _make_optimiser, _train_step, ensemble_loss

OBS, ACT = 11, 3


def teacher_data(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs [s, a] and targets [s' - s, r] from a fixed random tanh network plus noise."""
    teacher = torch.Generator().manual_seed(2022)  # the same system whatever the sample seed
    w1 = torch.randn(OBS + ACT, 64, generator=teacher) / (OBS + ACT) ** 0.5
    w2 = torch.randn(64, OBS + 1, generator=teacher) / 8.0
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, OBS + ACT, generator=g)
    y = 0.3 * torch.tanh(torch.tanh(x @ w1) @ w2 * 3.0) + 0.01 * torch.randn(n, OBS + 1, generator=g)
    return x, y


def forward(net: GaussianEnsemble, x: torch.Tensor, layout: str):
    if layout == "batched":
        return net(x)
    outs = [net.forward_member(x[m], m) for m in range(x.shape[0])]
    return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])


def make_step(net: GaussianEnsemble, layout: str, precision: str, fused: bool = False):
    """One training step as ``fit_dynamics`` takes it: its optimiser (Adam with coupled L2), loss (Gaussian NLL + the log-std bound penalty) and, for the batched layout, its
    own ``_train_step``; the loop layout runs the same loss member by member."""
    cfg = DynamicsConfig(fused_adam=fused)
    opt = _make_optimiser(net, cfg)
    if layout == "batched":
        return lambda x, y: _train_step(net, opt, x, y, cfg, precision)

    def step(x: torch.Tensor, y: torch.Tensor) -> float:
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else nullcontext()
        with ctx:
            mean, logstd = forward(net, x, layout)
        loss, _ = ensemble_loss(net, mean.float(), logstd.float(), y, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    return step


def batches(x: torch.Tensor, y: torch.Tensor, members: int, batch: int, steps: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(x), (members, batch), generator=g)
        yield x[idx], y[idx]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=400, help="training steps for the accuracy guard")
    parser.add_argument("--timed-steps", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--guard-data", help="D4RL-layout HDF5 file for the real-data accuracy guard")
    parser.add_argument("--guard-epochs", type=int, default=20)
    args = parser.parse_args()
    if args.guard_data:
        torch.set_num_threads(args.threads)
        real_data_guard(args.guard_data, args.guard_epochs)
        return
    torch.set_num_threads(args.threads)
    cfg = DynamicsConfig()
    e, b = cfg.ensemble_size, cfg.batch_size
    x, y = teacher_data(50_000)
    x_hold, y_hold = teacher_data(1000, seed=1)
    torch.manual_seed(0)
    init = GaussianEnsemble(OBS + ACT, OBS + 1, cfg)
    bf16_ok = torch.backends.mkldnn.is_available() and _cpu_has("amx_bf16", "avx512_bf16")
    variants = [("loop", "fp32", False), ("batched", "fp32", False), ("batched", "fp32", True)]
    if bf16_ok:
        variants += [("loop", "bf16", False), ("batched", "bf16", False), ("batched", "bf16", True)]
    else:
        print("this CPU reports no AMX/AVX-512 bf16: the bf16 variants are skipped")
    results = {}
    for layout, precision, fused in variants:
        name = f"{layout}/{precision}" + ("+fused" if fused else "")
        net = copy.deepcopy(init)
        step = make_step(net, layout, precision, fused)
        for bx, by in batches(x, y, e, b, 5, seed=9):  # warm-up
            step(bx, by)
        rates = []
        for r in range(args.repeats):
            data = list(batches(x, y, e, b, args.timed_steps, seed=10 + r))
            t0 = time.perf_counter()
            for bx, by in data:
                step(bx, by)
            rates.append(args.timed_steps * e * b / (time.perf_counter() - t0))
        # Accuracy guard: same initial weights, same batches, fixed number of steps.
        net = copy.deepcopy(init)
        step = make_step(net, layout, precision, fused)
        for bx, by in batches(x, y, e, b, args.steps, seed=123):
            step(bx, by)
        with torch.no_grad():
            mean, _ = net(x_hold.expand(e, -1, -1))
            mse = float(((mean - y_hold) ** 2).mean())
        results[name] = {"samples_per_s": statistics.median(rates), "holdout_mse": mse, "rates": rates}
    base, plain = results["loop/fp32"], results["batched/fp32"]
    print(
        f"ensemble {e} x ({cfg.hidden_layers} x {cfg.hidden_units}) Swish, batch {b}/member, "
        f"inputs {OBS + ACT}, threads {args.threads}, torch {torch.__version__}, bf16 hardware: {bf16_ok}"
    )
    print(
        f"{'variant':<22}{'samples/s':>12}{'steps/s':>9}{'x loop/fp32':>13}{'x batched/fp32':>16}"
        f"{'hold-out MSE @' + str(args.steps):>20}{'vs fp32':>9}"
    )
    for name, r in results.items():
        fp32_ref = results[name.split("/")[0] + "/fp32"]["holdout_mse"]
        print(
            f"{name:<22}{r['samples_per_s']:>12.0f}{r['samples_per_s'] / (e * b):>9.1f}"
            f"{r['samples_per_s'] / base['samples_per_s']:>13.2f}{r['samples_per_s'] / plain['samples_per_s']:>16.2f}"
            f"{r['holdout_mse']:>20.5f}{(r['holdout_mse'] / fp32_ref - 1) * 100:>+8.1f}%"
        )
    print(json.dumps({"threads": args.threads, "results": results}))


def real_data_guard(path: str, epochs: int) -> None:
    from cabi_core.datasets.d4rl import qlearning_transitions, read_d4rl_file
    from cabi_core.models.dynamics import fit_dynamics

    data = qlearning_transitions(read_d4rl_file(path))
    out = {}
    # the plain baseline (fp32, Adam one tensor at a time), then the fast paths
    for name, precision, fused in (("fp32", "fp32", False), ("bf16", "bf16", False), ("bf16+fused", "bf16", True)):
        cfg = DynamicsConfig(epochs=epochs, precision=precision, fused_adam=fused)
        _, report = fit_dynamics(data, "forward", cfg, seed=0)
        elite_mse = sum(report.best_holdout_mse[m] for m in report.elites) / len(report.elites)
        out[name] = {
            "elite_holdout_mse": elite_mse,
            "seconds": report.seconds,
            "samples_per_s": report.samples_per_second,
        }
        print(
            f"{name}: {len(data):,} rows, {epochs} epochs, elites' hold-out MSE {elite_mse:.5f}, "
            f"{report.seconds:.0f} s ({report.samples_per_second:,.0f} samples/s)",
            flush=True,
        )
    summary = {}
    for name in ("bf16", "bf16+fused"):
        gap = out[name]["elite_holdout_mse"] / out["fp32"]["elite_holdout_mse"] - 1
        speed = out[name]["samples_per_s"] / out["fp32"]["samples_per_s"]
        summary[name] = {"mse_gap": gap, "speedup": speed}
        print(
            f"{name} vs fp32: hold-out MSE {gap * 100:+.2f} % "
            f"(guard: within 2 %: {'pass' if abs(gap) <= 0.02 else 'FAIL'}), speed {speed:.2f}x"
        )
    print(json.dumps({"guard_data": path, "epochs": epochs, "results": out, "vs_fp32": summary}))


def _cpu_has(*flags: str) -> bool:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in text for f in flags)


if __name__ == "__main__":
    main()
