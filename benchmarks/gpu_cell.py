"""The GPU check: each stage's rate on a CUDA GPU and on this machine's CPU, and what a paper-budget
cell and the paper's grid cost at those rates, priced with ``--plan``'s own arithmetic.

    python benchmarks/gpu_cell.py                       # from the repo root, on a GPU machine
    python benchmarks/gpu_cell.py --device cpu --quick  # the same script on a CPU only (a dry run)
    python benchmarks/gpu_cell.py --wheels wheels/      # our dependencies installed offline first

Timed, each on every device asked for (``--device``, default: the first GPU and the CPU): the
paper-size ensemble training step (7 members, 4 x 400, batch 256, in the precision the fit takes
there, fused Adam), a paper-size CVAE step (750 x 2), one imagination round (the dataset's horizons,
k = 20 double check; 60k start states per direction on a GPU as the paper rolls out, 10k on a CPU
scaled linearly to 60k), and each learner's update alone and with ``--stack`` seeds stacked. On a
device with bf16 the stack is also timed in bf16 (the grid's ``--seed-precision bf16``, with the
stack's fused Adam); on CUDA the learner updates are also timed with fused Adam and with their
networks compiled (``torch.compile``, which captures CUDA graphs in ``reduce-overhead`` mode), the small networks' steps being launch-bound there; each
variant is kept in the table only if it ran, and the fastest sets the price beside the eager one.
The pipeline itself trains eagerly, so the eager price is what a cell costs today.

Pricing is :func:`flows.grid.pricing.stage_seconds` (budgets of the paper's configs over
the measured rates, evaluation episodes at full length) and :func:`~flows.grid.pricing.makespan`
for the grid: a hopper-medium CABI+TD3_BC cell with hopper's shapes, a door-human CABI+BCQ cell
with door's, and the 135-cell grid (27 datasets x 5 seeds, CABI, the paper's learner per domain),
each MuJoCo cell at the hopper-shaped rates and each Adroit cell at the door-shaped ones (on a
GPU these small shapes cost about the same; on a CPU the grid price is a rough one). The grid runs
its cells one after another on the one GPU (``--slots`` changes that).

Environment steps stay on the CPU (the policy acts on the device); their rate is measured with
the real environments when gymnasium and MuJoCo import, else taken from ``--env-steps``.

Every timing synchronises the GPU before the clock is read; each figure is the median of
``--repeats`` timed windows after a warm-up. Prints tables and one JSON line (``--out`` writes it).
Needs torch; our other dependencies (pydantic, numpy, h5py, zarr, gymnasium, …) either importable
or installable offline from ``--wheels``. The whole check is sized to finish in a few minutes on
one H100 (``--budget`` seconds caps the compile trials).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# why: every import of torch and of our packages is inside the functions, made after
# ensure_imports has put the checkout (and any offline-installed dependencies) on the path
REPO = Path(__file__).resolve().parents[1]
SHAPES = {"hopper-medium": (11, 3), "door-human": (39, 28)}  # obs, act
NEEDED = ["pydantic", "numpy", "h5py", "zarr", "tqdm", "gymnasium"]  # gymnasium_robotics optional: Adroit envs


def ensure_imports(wheels: str | None) -> None:
    """Our packages from the checkout; their dependencies installed offline from ``wheels`` into a
    temporary folder when this Python lacks them (a GPU machine may have torch only)."""
    sys.path.insert(0, str(REPO))
    missing = [name for name in NEEDED if _missing(name)]
    if not missing:
        return
    if not wheels:
        sys.exit(f"missing {', '.join(missing)}: install them, or pass --wheels DIR (see the README)")
    target = Path(tempfile.mkdtemp(prefix="cabi-wheels-"))
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-index", "--find-links", wheels]
    extras = ["gymnasium[mujoco]" if name == "gymnasium" else name for name in missing]
    subprocess.run([*cmd, "--target", str(target), *extras], check=True)
    sys.path.insert(0, str(target))


def _missing(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is None


# ---- timing ---------------------------------------------------------------------------------


def timed(step: Callable[[], Any], device: Any, seconds: float, repeats: int, warmup: int = 3) -> float:
    """Calls per second of ``step``: the median of ``repeats`` windows of about ``seconds`` each,
    the GPU synchronised before every clock reading."""
    import torch

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(warmup):
        step()
    sync()
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds / 4 or n < 2:  # a probe sizes the windows
        step()
        n += 1
    sync()
    per_window = max(1, int(n * seconds / max(time.perf_counter() - t0, 1e-9)))
    rates = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        for _ in range(per_window):
            step()
        sync()
        rates.append(per_window / (time.perf_counter() - t0))
    return statistics.median(rates)


def synthetic(obs_dim: int, act_dim: int, n: int, seed: int = 0) -> Any:
    from flows.grid.pricing import _synthetic

    return _synthetic(obs_dim, act_dim, n, seed)


# ---- the stages -----------------------------------------------------------------------------


def ensemble_rate(device: Any, shape: tuple[int, int], seconds: float, repeats: int, compiled: bool = False) -> dict:
    """Training steps/s of the paper's ensemble (all members, one batch each)."""
    import torch

    from cabi_core.models.dynamics import (
        DynamicsConfig,
        GaussianEnsemble,
        _make_optimiser,
        _train_step,
        training_precision,
    )

    cfg = DynamicsConfig()
    obs, act = shape
    precision = training_precision(cfg, device)
    net = GaussianEnsemble(obs + act, obs + 1, cfg).to(device)
    if compiled:
        net.compile()
    opt = _make_optimiser(net, cfg)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(cfg.ensemble_size, cfg.batch_size, obs + act, generator=gen).to(device)
    y = torch.randn(cfg.ensemble_size, cfg.batch_size, obs + 1, generator=gen).to(device)
    rate = timed(lambda: _train_step(net, opt, x, y, cfg, precision), device, seconds, repeats)
    return {"steps_per_s": rate, "precision": precision, "compiled": compiled}


def cvae_rate(device: Any, shape: tuple[int, int], seconds: float, repeats: int) -> dict:
    import numpy as np
    import torch

    from cabi_core.models.cvae import ConditionalVAE, CVAEConfig

    cfg = CVAEConfig()
    obs, act = shape
    net = ConditionalVAE(obs, act, np.ones(act, np.float32), cfg).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    cond, actions = torch.randn(cfg.batch_size, obs, device=device), torch.rand(cfg.batch_size, act, device=device)

    def step() -> None:
        loss, _ = net.loss(cond, actions, cfg.kl_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return {"steps_per_s": timed(step, device, seconds, repeats)}


def imagination_round(device: Any, task: str, rollout_batch: int, repeats: int) -> dict:
    """Seconds of one CABI round (both directions, the task's horizons) with paper-size models,
    from ``rollout_batch`` start states per direction, and a rollout step's seconds at the paper's
    60k (scaled linearly from a smaller measured batch: the CPU's cost is per row)."""
    import numpy as np
    import torch

    from cabi_core.datasets.registry import get_spec
    from cabi_core.imagination import ImaginationConfig, ImaginationModels, imagine
    from cabi_core.models.cvae import ConditionalVAE, CVAEConfig, RolloutPolicy
    from cabi_core.models.dynamics import DynamicsConfig, DynamicsModel, GaussianEnsemble

    spec = get_spec(task)
    obs, act = spec.obs_dim, spec.act_dim
    dyn, cv = DynamicsConfig(), CVAEConfig()
    settings = spec.settings("td3_bc" if spec.domain != "adroit" else "bcq")
    im = ImaginationConfig(
        rollout_batch=rollout_batch,
        rounds=1,
        capacity=10**9,
        forward_horizon=settings.forward_horizon,
        backward_horizon=settings.backward_horizon,
    )

    def model(direction: str) -> DynamicsModel:
        net = GaussianEnsemble(obs + act, obs + 1, dyn).to(device).eval()
        return DynamicsModel(direction, obs, act, dyn, net, list(range(dyn.num_elites)))  # type: ignore[arg-type]

    def policy(direction: str) -> RolloutPolicy:
        net = ConditionalVAE(obs, act, np.ones(act, np.float32), cv).to(device).eval()
        return RolloutPolicy(direction, cv, net)  # type: ignore[arg-type]

    models = ImaginationModels(model("forward"), model("backward"), policy("forward"), policy("backward"))
    data = synthetic(obs, act, 20_000)
    runs = []
    for i in range(repeats + 1):  # the first is a warm-up
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        imagine(data, models, im, seed=i)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        runs.append(time.perf_counter() - t0)
    steps = settings.forward_horizon + settings.backward_horizon
    seconds = statistics.median(runs[1:])
    paper = ImaginationConfig().rollout_batch
    step_s = seconds / steps * paper / rollout_batch
    return {"round_s": seconds, "step_s": step_s, "measured_batch": rollout_batch, "steps": steps}


def learner_rates(
    device: Any, base: str, shape: tuple[int, int], stack: int, seconds: float, repeats: int, deadline: float
) -> dict:
    """Updates/s of one learner and seed-updates/s of ``stack`` seeds stacked: eager, and on CUDA
    with fused Adam and with compiled networks (while ``deadline`` allows)."""
    out: dict[str, Any] = {}
    for variant in learner_variants(device):
        if variant == "compiled" and time.time() > deadline:
            out["skipped"] = "compile trials skipped: --budget spent"
            break
        # bf16 is a layout of the stack only (the grid's --seed-precision bf16)
        for layout, n in (("single", 1), ("stacked", stack)) if variant != "bf16" else (("stacked", stack),):
            try:
                step = _learner_step(device, base, shape, n if layout == "stacked" else 0, variant)
                rate = timed(step, device, seconds, repeats) * (n if layout == "stacked" else 1)
            except Exception as err:  # a variant this torch cannot run is reported, not fatal
                out[f"{layout}_{variant}_error"] = f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"
                continue
            out[f"{layout}_{variant}"] = rate
    return out


def learner_variants(device: Any) -> list[str]:
    """eager everywhere; the bf16 stack (with its fused Adam) where the device has bf16; on CUDA
    also fused Adam and compiled networks."""
    from cabi_core.hardware import choose_precision

    try:
        bf16 = choose_precision("bf16", guard_passed=True, device=device) == "bf16"
    except ValueError:  # no bf16 on this device
        bf16 = False
    return ["eager", *(["bf16"] if bf16 else []), *(["fused", "compiled"] if device.type == "cuda" else [])]


def _learner_step(device: Any, base: str, shape: tuple[int, int], stack: int, variant: str) -> Callable[[], Any]:
    import torch

    trainee, step = learner_trainee(device, base, shape, stack, "bf16" if variant == "bf16" else "fp32")
    if variant in ("fused", "compiled"):
        _fuse_adams(trainee)
    if variant == "compiled":
        mode = "reduce-overhead" if device.type == "cuda" else "default"  # CUDA graphs on a GPU
        for module in vars(trainee).values():
            if isinstance(module, torch.nn.Module):
                module.compile(mode=mode)
    return step


def learner_trainee(
    device: Any, base: str, shape: tuple[int, int], stack: int, precision: str = "fp32"
) -> tuple[Any, Callable[[], Any]]:
    """A learner (``stack`` 0) or ``stack`` seeds stacked in ``precision``, on synthetic rows of
    ``shape``, and one update of it on fresh batches."""
    import numpy as np
    import torch

    from cabi_core.agents import STACKED, make_learner
    from cabi_core.training.mixing import MixedSampler

    obs, act = shape
    real, imagined = synthetic(obs, act, 100_000, 0), synthetic(obs, act, 50_000, 1)
    seeds = range(max(stack, 1))
    preset = "cabi_code" if base == "bcq" else None
    agents = [make_learner(base, obs, act, preset, seed=s) for s in seeds]
    for agent in agents:
        agent.prepare(real, episode_returns=np.array([0.0, 1000.0]))
        agent.to(device)
    samplers = [MixedSampler(real, imagined, eta=0.5, batch_size=256, seed=s, device=device) for s in seeds]
    if not stack:
        learner = agents[0]
        return learner, lambda: learner.update(samplers[0].sample())
    stacked = STACKED[base](agents, [torch.Generator().manual_seed(s) for s in seeds], precision=precision)
    return stacked, lambda: stacked.update([s.sample() for s in samplers])


def _fuse_adams(trainee: Any) -> None:
    """Each Adam of ``trainee`` switched to the fused kernel in place (as the bf16 stack does)."""
    import torch

    from cabi_core.agents.stacked import use_fused_kernel

    for opt in vars(trainee).values():
        if isinstance(opt, torch.optim.Adam):
            use_fused_kernel(opt)


def env_rate(task: str, fallback: float | None, other: dict | None) -> dict:
    """Environment steps/s on the CPU with a random policy (the learner's act is timed apart).
    Where the environment cannot be made (gymnasium-robotics, 26 MB, is not among the wheels sent), the rate is
    ``--env-steps`` or else the other task's measured one; evaluations are a small share of a cell."""
    try:
        from cabi_core.envs import make_env

        env = make_env(task, seed=0)
    except Exception as err:
        why = f"{type(err).__name__}: {str(err)[:120]}"
        if fallback is not None:
            return {"steps_per_s": fallback, "source": f"--env-steps ({why})"}
        if other is not None:
            return {"steps_per_s": other["steps_per_s"], "source": f"the other task's ({why})"}
        sys.exit(f"cannot make {task} here ({why}); pass --env-steps N")
    env.reset(seed=0)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < 2.0:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n += 1
        if term or trunc:
            env.reset()
    env.close()
    return {"steps_per_s": n / (time.perf_counter() - t0), "source": "measured"}


def act_rate(device: Any, base: str, shape: tuple[int, int], seconds: float, repeats: int) -> float:
    """Policy calls/s on one observation (an evaluation's per-step cost besides the environment)."""
    import numpy as np

    from cabi_core.agents import make_learner

    preset = "cabi_code" if base == "bcq" else None
    learner = make_learner(base, *shape, preset, seed=0).to(device)
    obs = np.zeros(shape[0], np.float32)
    return timed(lambda: learner.act(obs), device, seconds, repeats)


# ---- pricing ---------------------------------------------------------------------------------


def rates_for(measured: dict, device: str, task: str, base: str, variant: str, stack: int) -> Any:
    """:class:`~flows.grid.pricing.Rates` of ``task``'s shape on ``device`` with the
    learner ``variant``'s rate (eager when that variant did not run)."""
    from flows.grid.pricing import Rates

    m = measured[device][task]
    learner = m["learners"][base]
    single = learner.get(f"single_{variant}", learner["single_eager"])
    stacked = learner.get(f"stacked_{variant}", learner.get("stacked_eager"))
    # an evaluation step: the environment on the CPU and one policy call on the device
    env_steps = 1.0 / (1.0 / m["env"]["steps_per_s"] + 1.0 / m["act"][base])
    return Rates(
        m["ensemble"]["steps_per_s"],
        m["cvae"]["steps_per_s"],
        m["imagination"]["step_s"],
        single,
        env_steps,
        stacked,
        stack,
    )


def price(measured: dict, device: str, variant: str, stack: int, slots: int) -> dict:
    from cabi_core.datasets.registry import get_spec
    from cabi_core.pipeline.config import CellRequest
    from flows.grid.parameters import GridParams
    from flows.grid.pricing import dataset_rows, makespan, stage_seconds

    def cell_seconds(cfg: Any, stacked: bool = False) -> dict[str, float]:
        shape_task = "door-human" if get_spec(cfg.task).domain == "adroit" else "hopper-medium"
        rates = rates_for(measured, device, shape_task, cfg.base, variant, stack)
        return stage_seconds(cfg, dataset_rows(cfg.task)[0], rates, stacked=stacked)

    out: dict[str, Any] = {}
    for name, task, base in (("hopper-medium cabi+td3_bc", "hopper-medium", "td3_bc"), ("door-human cabi+bcq", "door-human", "bcq")):  # fmt: skip
        stages = cell_seconds(CellRequest(task=task, base=base, method="cabi", preset="paper").resolve())
        out[name] = {"hours": sum(stages.values()) / 3600, "stages_s": stages}
    cells = GridParams(device="cpu").cells()
    single = [sum(cell_seconds(c).values()) for c in cells]
    out["grid"] = {"cells": len(cells), "days": makespan(single, slots) / 86400, "slots": slots}
    # the bf16 variant prices the grid's --seed-precision bf16, which also stacks BCQ's seeds
    precision = "bf16" if variant == "bf16" else "fp32"
    units = GridParams(device="cpu", seed_layout="stacked", seed_precision=precision).units()
    stacked = [sum(sum(cell_seconds(c, stacked=len(u) > 1).values()) for c in u) for u in units]
    out["grid stacked seeds"] = {"units": len(units), "days": makespan(stacked, slots) / 86400, "slots": slots}
    return out


# ---- the check -------------------------------------------------------------------------------


def measure(device: Any, args: argparse.Namespace, deadline: float) -> dict:
    out: dict[str, Any] = {}
    for task, shape in SHAPES.items():
        log(f"[{device}] {task}: ensemble step …")
        m: dict[str, Any] = {"ensemble": ensemble_rate(device, shape, args.seconds, args.repeats)}
        if device.type == "cuda" and time.time() < deadline:
            try:
                m["ensemble_compiled"] = ensemble_rate(device, shape, args.seconds, args.repeats, compiled=True)
            except Exception as err:
                m["ensemble_compiled"] = {"error": f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"}
        log(f"[{device}] {task}: CVAE step, imagination round …")
        m["cvae"] = cvae_rate(device, shape, args.seconds, args.repeats)
        batch = args.rollout_batch or (60_000 if device.type == "cuda" else 10_000)
        m["imagination"] = imagination_round(device, task, batch, max(1, args.repeats - 2))
        m["env"] = env_rate(task, args.env_steps, next((t["env"] for t in out.values()), None))
        m["learners"], m["act"] = {}, {}
        for base in args.learners:
            log(f"[{device}] {task}: {base} updates (single, {args.stack} stacked) …")
            m["learners"][base] = learner_rates(device, base, shape, args.stack, args.seconds, args.repeats, deadline)
            m["act"][base] = act_rate(device, base, shape, args.seconds / 2, args.repeats)
        out[task] = m
    return out


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def tables(result: dict) -> str:
    lines = []
    for device, per_task in result["measured"].items():
        lines.append(f"\n## {device}: {result['hardware'][device]}")
        for task, m in per_task.items():
            ens = m["ensemble"]
            comp = m.get("ensemble_compiled", {})
            extra = f", compiled {comp['steps_per_s']:.0f}" if "steps_per_s" in comp else ""
            lines.append(
                f"{task}: ensemble {ens['steps_per_s']:.1f} steps/s ({ens['precision']}{extra}); "
                f"CVAE {m['cvae']['steps_per_s']:.0f} steps/s; imagination round {m['imagination']['round_s']:.2f} s "
                f"at {m['imagination']['measured_batch']} starts; "
                f"env {m['env']['steps_per_s']:.0f} steps/s ({m['env']['source']})"
            )
            for base, r in m["learners"].items():
                cells = ", ".join(f"{k} {v:.0f}" if isinstance(v, float) else f"{k}: {v}" for k, v in r.items())
                lines.append(f"  {base}: {cells} (updates/s; stacked = seed-updates/s)")
    lines.append("\n## prices (paper budgets, --plan's arithmetic)")
    for key, p in result["prices"].items():
        cell_a, cell_b = p["hopper-medium cabi+td3_bc"]["hours"], p["door-human cabi+bcq"]["hours"]
        lines.append(
            f"{key}: hopper-medium CABI+TD3_BC {cell_a:.2f} h, door-human CABI+BCQ {cell_b:.2f} h, "
            f"grid {p['grid']['days']:.2f} days ({p['grid']['cells']} cells, {p['grid']['slots']} at a time), "
            f"seeds stacked {p['grid stacked seeds']['days']:.2f} days"
        )
    return "\n".join(lines)


def hardware_line(device: Any) -> str:
    import torch

    from cabi_core.hardware import detect

    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}, CUDA {torch.version.cuda}"
    return detect().summary()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", nargs="+", default=None, help="devices to time (default: cuda:0 and cpu)")
    p.add_argument("--learners", nargs="+", default=["td3_bc", "bcq", "iql"])
    p.add_argument("--stack", type=int, default=5, help="seeds trained together")
    p.add_argument("--seconds", type=float, default=1.0, help="length of one timed window")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--rollout-batch",
        type=int,
        default=None,
        help="start states per direction of the timed round (default: the paper's 60k on a GPU, 10k on a CPU)",
    )
    p.add_argument("--env-steps", type=float, default=None, help="env steps/s where MuJoCo is missing")
    p.add_argument("--slots", type=int, default=1, help="grid cells at a time on the one GPU")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (the cell's default: 1)")
    p.add_argument("--budget", type=float, default=240, help="seconds after which compile trials are skipped")
    p.add_argument("--quick", action="store_true", help="short windows and a small rollout batch (a dry run)")
    p.add_argument("--wheels", default=None, help="a folder of wheels to install missing dependencies from")
    p.add_argument("--out", type=Path, default=None, help="write the JSON result here too")
    args = p.parse_args(argv)
    if args.quick:
        args.seconds, args.repeats, args.rollout_batch = 0.3, 1, 2_000
    ensure_imports(args.wheels)
    import torch

    from cabi_core.hardware import DeviceUnavailable, device_info, resolve_device

    torch.set_num_threads(args.threads)
    settings = args.device or (["cuda:0", "cpu"] if torch.cuda.is_available() else ["cpu"])
    if not torch.cuda.is_available():
        log("no GPU: torch sees no CUDA device here, so only the CPU is timed")
    try:
        devices = [resolve_device(s) for s in settings]
    except DeviceUnavailable as err:
        sys.exit(f"error: {err}")
    started = time.time()
    deadline = started + args.budget
    result: dict[str, Any] = {"measured": {}, "hardware": {}, "device_info": {}, "prices": {}}
    for device in devices:
        result["measured"][str(device)] = measure(device, args, deadline)
        result["hardware"][str(device)] = hardware_line(device)
        result["device_info"][str(device)] = device_info(device)
    if not {"td3_bc", "bcq"} <= set(args.learners):
        sys.exit("pricing needs the paper's learners: --learners td3_bc bcq [iql]")
    for device in devices:
        for variant in learner_variants(device):
            result["prices"][f"{device} {variant}"] = price(
                result["measured"], str(device), variant, args.stack, args.slots
            )
    result["seconds"] = time.time() - started
    result["settings"] = {k: v for k, v in vars(args).items() if k not in ("out", "wheels")}
    print(tables(result))
    line = json.dumps(result, default=str)
    print(line)
    if args.out:
        args.out.write_text(line + "\n")
    log(f"done in {result['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("CABI_DOWNLOAD", "0")
    sys.exit(main())
