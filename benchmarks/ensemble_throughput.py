"""Ensemble training throughput at the paper's size, with an accuracy guard.

    python benchmarks/ensemble_throughput.py [--threads 2] [--steps 400] [--repeats 3]
    python benchmarks/ensemble_throughput.py --guard-data hopper-medium.hdf5 [--guard-epochs 20]
    python benchmarks/ensemble_throughput.py --step-compare [--threads 1] [--rounds 9] [--steps 400]
    python benchmarks/ensemble_throughput.py --breakdown [--threads 1] [--timed-steps 40]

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

``--step-compare`` times the bf16 + fused Adam step ``fit_dynamics`` takes (``_train_step``:
autocast and autograd) against two candidates kept here as trials: a hand-written trunk
(``hand_written_step``: bf16 weight copies and fp32 gradient buffers kept between steps, each
layer cast just before its matmul, the trunk's backward written out, autograd only on the head's
small output), and the same one member at a time (``per_member_pass``: a member's weights and
activations stay in cache from layer to layer). Both run the current step's bf16 ops, so their
weights must equal its bit for bit; the script checks that. All run in alternating windows in
one process, the order flipped each round, so a machine shared with other work slows them
alike. It prints each step's median samples/s and matmul GFLOP/s (counted by
``torch.utils.flop_counter``) by wall clock and by process CPU time (less disturbed by other
processes on the cores), their share of a bare bf16 ``bmm`` at the ensemble's hidden shape
timed in the same rounds and clock, the median of the per-round ratios to the current step,
and the hold-out MSE of each after ``--steps`` steps from the same weights on the same batches.

``--breakdown`` says where the step ``fit_dynamics`` takes spends its time: the torch profiler's
self time per op over ``--timed-steps`` steps, grouped (matmuls, casts and copies, Adam, the
Swish activations, the rest: loss, bounds, autograd), scaled to the step's unprofiled wall time,
beside two floors measured in the same run: the step's matmul FLOPs at a bare bf16 ``bmm``'s rate
at the ensemble's hidden shape, and Adam's memory traffic (28 bytes per parameter: read parameter,
gradient and both moments, write three) at the bandwidth of a large in-place add on this core.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import cast

import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from cabi_core.hardware import detect
from cabi_core.models.dynamics import (
    DynamicsConfig,
    EnsembleLinear,
    GaussianEnsemble,
    _make_optimiser,
    _train_step,
    ensemble_loss,
    training_precision,
)

OBS, ACT = 11, 3


def teacher_setup() -> tuple[DynamicsConfig, GaussianEnsemble, tuple[torch.Tensor, ...]]:
    """The paper's ensemble config, the initial weights every variant starts from (torch seed 0),
    and the teacher system's training rows and hold-out rows (x, y, x_hold, y_hold)."""
    cfg = DynamicsConfig()
    x, y = teacher_data(50_000)
    x_hold, y_hold = teacher_data(1000, seed=1)
    torch.manual_seed(0)
    return cfg, GaussianEnsemble(OBS + ACT, OBS + 1, cfg), (x, y, x_hold, y_hold)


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
    parser.add_argument("--step-compare", action="store_true", help="the bf16 CPU step against autocast")
    parser.add_argument("--rounds", type=int, default=9, help="alternating windows for --step-compare")
    parser.add_argument("--breakdown", action="store_true", help="where the step's time goes, against its floors")
    args = parser.parse_args()
    if args.breakdown:
        torch.set_num_threads(args.threads)
        breakdown(max(args.timed_steps, 20))
        return
    if args.step_compare:
        torch.set_num_threads(args.threads)
        step_compare(args.rounds, args.timed_steps, args.steps)
        return
    if args.guard_data:
        torch.set_num_threads(args.threads)
        real_data_guard(args.guard_data, args.guard_epochs)
        return
    torch.set_num_threads(args.threads)
    cfg, init, (x, y, x_hold, y_hold) = teacher_setup()
    e, b = cfg.ensemble_size, cfg.batch_size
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


StepFn = Callable[[torch.Tensor, torch.Tensor], float]
BF16 = torch.bfloat16


class Bf16Workspace:
    """bf16 copies of an ensemble's layers and fp32 gradient buffers, kept between steps."""

    def __init__(self, net: GaussianEnsemble) -> None:
        self.layers: list[EnsembleLinear] = [*cast(list[EnsembleLinear], list(net.hidden)), net.head]
        self.weights = [torch.empty_like(layer.weight, dtype=BF16) for layer in self.layers]
        self.biases = [torch.empty_like(layer.bias, dtype=BF16) for layer in self.layers]
        self.weight_grads = [torch.empty_like(layer.weight) for layer in self.layers]
        self.bias_grads = [torch.empty_like(layer.bias) for layer in self.layers]

    def refresh(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Layer ``i``'s bf16 (bias, weight), cast just before its matmul reads them."""
        self.weights[i].copy_(self.layers[i].weight)
        return self.biases[i].copy_(self.layers[i].bias), self.weights[i]


@torch.no_grad()
def hand_written_trunk(net: GaussianEnsemble, ws: Bf16Workspace, x: torch.Tensor):
    """(head output, each layer's input, each hidden pre-activation), all bf16."""
    h = ((x - net.input_mean) / net.input_std).to(BF16)
    inputs, pre = [], []
    for i in range(len(ws.layers) - 1):
        inputs.append(h)
        bias, weight = ws.refresh(i)
        pre.append(torch.baddbmm(bias, h, weight))
        h = nn.functional.silu(pre[-1])
    inputs.append(h)
    bias, weight = ws.refresh(len(ws.layers) - 1)
    return torch.baddbmm(bias, h, weight), inputs, pre


@torch.no_grad()
def hand_written_backward(ws: Bf16Workspace, grad: torch.Tensor, inputs, pre) -> None:
    """Each layer's gradients into ``ws``'s fp32 buffers: the bf16 ops, in the layouts, that
    autograd runs through autocast (so the two steps agree bit for bit)."""
    g = grad.to(BF16)
    for i in range(len(ws.layers) - 1, -1, -1):
        ws.weight_grads[i].copy_(torch.bmm(inputs[i].transpose(1, 2), g))
        ws.bias_grads[i].copy_(g.sum(1, keepdim=True))
        if i > 0:
            g = torch.ops.aten.silu_backward(torch.bmm(g, ws.weights[i].transpose(1, 2)), pre[i - 1])
    for layer, gw, gb in zip(ws.layers, ws.weight_grads, ws.bias_grads, strict=True):
        layer.weight.grad, layer.bias.grad = gw, gb


@torch.no_grad()
def per_member_pass(net: GaussianEnsemble, ws: Bf16Workspace, x: torch.Tensor):
    """The trunk one member at a time (cast, then every layer), so a member's bf16 weights and
    activations (~2 MB) stay in cache from one layer to the next."""
    outs, saved = [], []
    for m in range(x.shape[0]):
        w = [layer.weight[m].to(BF16) for layer in ws.layers]
        b = [layer.bias[m, 0].to(BF16) for layer in ws.layers]
        h = ((x[m] - net.input_mean) / net.input_std).to(BF16)
        inputs, pre = [], []
        for i in range(len(ws.layers) - 1):
            inputs.append(h)
            pre.append(torch.addmm(b[i], h, w[i]))
            h = nn.functional.silu(pre[-1])
        inputs.append(h)
        outs.append(torch.addmm(b[-1], h, w[-1]))
        saved.append((w, inputs, pre))
    return torch.stack(outs), saved


@torch.no_grad()
def per_member_backward(ws: Bf16Workspace, grad: torch.Tensor, saved) -> None:
    for m, (w, inputs, pre) in enumerate(saved):
        g = grad[m].to(BF16)
        for i in range(len(ws.layers) - 1, -1, -1):
            ws.weight_grads[i][m].copy_(torch.mm(inputs[i].t(), g))
            ws.bias_grads[i][m, 0].copy_(g.sum(0))
            if i > 0:
                g = torch.ops.aten.silu_backward(torch.mm(g, w[i].t()), pre[i - 1])
    for layer, gw, gb in zip(ws.layers, ws.weight_grads, ws.bias_grads, strict=True):
        layer.weight.grad, layer.bias.grad = gw, gb


def hand_written_step(net: GaussianEnsemble, opt: torch.optim.Optimizer, cfg: DynamicsConfig, tiled: bool) -> StepFn:
    ws = Bf16Workspace(net)

    def step(x: torch.Tensor, y: torch.Tensor) -> float:
        if tiled:
            out, saved = per_member_pass(net, ws, x)
        else:
            out, inputs, pre = hand_written_trunk(net, ws, x)
        opt.zero_grad(set_to_none=True)
        head = out.float().requires_grad_()
        mean, raw = head.chunk(2, dim=-1)
        loss, _ = ensemble_loss(net, mean, net._bound(raw), y, cfg)
        loss.backward()  # the log-std bounds' gradients, and the head output's
        grad = cast(torch.Tensor, head.grad)
        if tiled:
            per_member_backward(ws, grad, saved)
        else:
            hand_written_backward(ws, grad, inputs, pre)
        opt.step()
        return float(loss.detach())

    return step


def bf16_step(net: GaussianEnsemble, name: str) -> StepFn:
    cfg = DynamicsConfig(fused_adam=True)
    opt = _make_optimiser(net, cfg)
    if name != "current":
        return hand_written_step(net, opt, cfg, tiled=name == "per-member")
    return lambda x, y: _train_step(net, opt, x, y, cfg, "bf16")


STEPS = ("current", "hand-written", "per-member")
CLOCKS = ("wall clock", "process CPU time")


def bmm_peak_window(window: int) -> tuple[float, float]:
    """GFLOP/s of a bare bf16 bmm at the ensemble's hidden shape (7 x 256 x 400 x 400), by wall
    clock and by process CPU time."""
    a = torch.randn(7, 256, 400).bfloat16()
    w = torch.randn(7, 400, 400).bfloat16()
    n = 4 * window
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        torch.bmm(a, w)
    gflop = n * 2 * 7 * 256 * 400 * 400 / 1e9
    return gflop / (time.perf_counter() - t0), gflop / (time.process_time() - c0)


def counted_flops(step: StepFn, bx: torch.Tensor, by: torch.Tensor) -> float:
    """Matmul FLOPs of one step, after a warm-up."""
    for _ in range(3):
        step(bx, by)
    with FlopCounterMode(display=False) as counter:
        step(bx, by)
    return float(counter.get_total_flops())


def alternating_rates(steps: dict[str, StepFn], data, rounds: int):
    """Steps/s of each step by wall clock and by process CPU time, one window each per round
    (order flipped every round), and the bare bmm's GFLOP/s in the same rounds."""
    wall: dict[str, list[float]] = {name: [] for name in steps}
    cpu: dict[str, list[float]] = {name: [] for name in steps}
    peak: list[tuple[float, float]] = []
    for r in range(rounds):
        for name in list(steps) if r % 2 == 0 else list(reversed(steps)):
            t0, c0 = time.perf_counter(), time.process_time()
            for sx, sy in data:
                steps[name](sx, sy)
            wall[name].append(len(data) / (time.perf_counter() - t0))
            cpu[name].append(len(data) / (time.process_time() - c0))
        peak.append(bmm_peak_window(len(data)))
    return wall, cpu, {clock: statistics.median(p) for clock, p in zip(CLOCKS, zip(*peak, strict=True), strict=True)}


def step_compare(rounds: int, window: int, guard_steps: int) -> None:
    cfg, init, (x, y, x_hold, y_hold) = teacher_setup()
    e, b = cfg.ensemble_size, cfg.batch_size
    bx, by = next(batches(x, y, e, b, 1, seed=9))
    steps = {name: bf16_step(copy.deepcopy(init), name) for name in STEPS}
    flops = {name: counted_flops(step, bx, by) for name, step in steps.items()}
    wall, cpu, peak = alternating_rates(steps, list(batches(x, y, e, b, window, seed=10)), rounds)
    trained = {name: trained_net(init, name, x, y, guard_steps) for name in STEPS}
    mse = {name: holdout_mse(net, x_hold, y_hold) for name, net in trained.items()}
    ref = trained["current"].state_dict()
    same = {name: all(torch.equal(ref[k], v) for k, v in net.state_dict().items()) for name, net in trained.items()}
    print(f"{detect().summary()}; torch {torch.__version__}; load average {os.getloadavg()[0]:.1f}")
    summary = {
        clock: report_compare(cfg, clock, r, flops, peak[clock], mse, guard_steps)
        for clock, r in zip(CLOCKS, (wall, cpu), strict=True)
    }
    print(f"weights after {guard_steps} steps bit for bit those of the current step: {same}")
    print(
        json.dumps(
            {"hardware": detect().to_dict(), "bmm_gflops": peak, "flops_per_step": flops, "identical": same, **summary}
        )
    )


def trained_net(init: GaussianEnsemble, name: str, x: torch.Tensor, y: torch.Tensor, n_steps: int) -> GaussianEnsemble:
    """A copy of ``init`` after ``n_steps`` of one step kind on the fixed batches."""
    cfg = DynamicsConfig()
    net = copy.deepcopy(init)
    step = bf16_step(net, name)
    for bx, by in batches(x, y, cfg.ensemble_size, cfg.batch_size, n_steps, seed=123):
        step(bx, by)
    return net


def holdout_mse(net: GaussianEnsemble, x_hold: torch.Tensor, y_hold: torch.Tensor) -> float:
    with torch.no_grad():
        mean, _ = net(x_hold.expand(net.head.weight.shape[0], -1, -1))
    return float(((mean - y_hold) ** 2).mean())


def report_compare(cfg, clock: str, rates, flops, peak: float, mse: dict[str, float], guard_steps: int) -> dict:
    """One table: each step's median rate by ``clock``, against the first step's in the same rounds."""
    samples = cfg.ensemble_size * cfg.batch_size
    base = next(iter(rates))
    print(
        f"bf16 + fused Adam step, ensemble {cfg.ensemble_size} x ({cfg.hidden_layers} x {cfg.hidden_units}), "
        f"batch {cfg.batch_size}/member; {len(rates[base])} alternating windows, medians by {clock}; "
        f"bare bf16 bmm 7x256x400x400: {peak:.0f} GFLOP/s (same clock, median over the same rounds)"
    )
    print(
        f"{'step':<14}{'samples/s':>11}{'GFLOP/s':>9}{'of bmm':>8}{'ratio':>7}"
        f"{'hold-out MSE @' + str(guard_steps):>20}{'change':>10}"
    )
    out = {}
    for name, r in rates.items():
        steps_s = statistics.median(r)
        gflops = steps_s * flops[name] / 1e9
        ratio = statistics.median(a / b for a, b in zip(r, rates[base], strict=True))
        change = mse[name] / mse[base] - 1
        out[name] = {
            "samples_per_s": steps_s * samples,
            "gflops": gflops,
            "share_of_bmm": gflops / peak,
            "ratio": ratio,
            "holdout_mse": mse[name],
            "mse_change": change,
            "steps_per_s": r,
        }
        print(
            f"{name:<14}{steps_s * samples:>11.0f}{gflops:>9.0f}{gflops / peak:>7.0%}{ratio:>7.2f}"
            f"{mse[name]:>20.6f}{change:>+9.3%}"
        )
    return out


OP_GROUPS = {
    "matmul": ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm"),
    "casts and copies": ("aten::copy_", "aten::_to_copy"),
    "Adam": ("aten::_fused_adam_", "aten::_foreach_add_", "aten::_foreach_mul_", "aten::_foreach_addcdiv_"),
    "Swish": ("aten::silu", "aten::silu_backward"),
}


def stream_bandwidth(mib: int = 64) -> float:
    """Bytes/s of an in-place fp32 add over two buffers far larger than the caches (read 2, write 1)."""
    n = mib << 18
    a, b = torch.ones(n), torch.ones(n)
    a.add_(b)
    t0 = time.perf_counter()
    for _ in range(10):
        a.add_(b)
    return 10 * 12 * n / (time.perf_counter() - t0)


def breakdown(steps: int) -> None:
    cfg, net, (x, y, _, _) = teacher_setup()
    opt, precision = _make_optimiser(net, cfg), training_precision(cfg)
    data = list(batches(x, y, cfg.ensemble_size, cfg.batch_size, steps, seed=10))

    def step(bx: torch.Tensor, by: torch.Tensor) -> float:
        return _train_step(net, opt, bx, by, cfg, precision)

    flops = counted_flops(step, *data[0])
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        for bx, by in data:
            step(bx, by)
        walls.append((time.perf_counter() - t0) / steps)
    wall = statistics.median(walls)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for bx, by in data:
            step(bx, by)
    self_us = {e.key: e.self_cpu_time_total for e in prof.key_averages()}
    total = sum(self_us.values())
    groups = {name: sum(self_us.get(op, 0.0) for op in ops) for name, ops in OP_GROUPS.items()}
    groups["the rest (loss, bounds, autograd, Python)"] = total - sum(groups.values())
    peak = statistics.median(bmm_peak_window(steps)[0] for _ in range(3)) * 1e9
    n_params = sum(p.numel() for p in net.parameters())
    bandwidth = stream_bandwidth()
    floors = {"matmul": flops / peak, "Adam": 28 * n_params / bandwidth}
    print(f"{detect().summary()}; torch {torch.__version__}; load average {os.getloadavg()[0]:.1f}")
    print(
        f"the {precision} + fused Adam step of fit_dynamics, ensemble {cfg.ensemble_size} x ({cfg.hidden_layers} x "
        f"{cfg.hidden_units}), batch {cfg.batch_size}/member: {wall * 1e3:.2f} ms/step "
        f"({cfg.ensemble_size * cfg.batch_size / wall:.0f} samples/s); bare bf16 bmm {peak / 1e9:.0f} GFLOP/s, "
        f"in-place add {bandwidth / 1e9:.1f} GB/s"
    )
    print(f"{'part':<42}{'ms/step':>9}{'share':>8}{'floor ms':>10}")
    out = {}
    for name, us in groups.items():
        ms = wall * 1e3 * us / total
        floor = floors.get(name)
        out[name] = {"ms": ms, "share": us / total, "floor_ms": None if floor is None else floor * 1e3}
        print(f"{name:<42}{ms:>9.2f}{us / total:>8.0%}" + (f"{floor * 1e3:>10.2f}" if floor is not None else ""))
    print(
        f"matmul floor {floors['matmul'] * 1e3:.2f} ms = {floors['matmul'] / wall:.0%} of the step; "
        f"with Adam's memory floor {(floors['matmul'] + floors['Adam']) * 1e3:.2f} ms = "
        f"{(floors['matmul'] + floors['Adam']) / wall:.0%}"
    )
    print(
        json.dumps(
            {
                "hardware": detect().to_dict(),
                "ms_per_step": wall * 1e3,
                "flops_per_step": flops,
                "bmm_gflops": peak / 1e9,
                "bandwidth_gbs": bandwidth / 1e9,
                "parts": out,
            }
        )
    )


def _cpu_has(*flags: str) -> bool:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in text for f in flags)


if __name__ == "__main__":
    main()
