"""Our components beside the authors' CABI code: the same weights, inputs and noise through both,
and the largest gap between what each computes.

A numerical check against the authors' release (dmksjfl/CABI, python package ``offlinerl``), run
by hand after a component changes; no test depends on it, and none of the authors' code enters
this repository: pass a checkout of it.

    git clone https://github.com/dmksjfl/CABI AUTHORS_DIR
    python benchmarks/authors_side_by_side.py --authors AUTHORS_DIR --commit <sha> [--out report.md]

``--out`` gets the table as markdown, or as JSON when the path ends in ``.json``; ``--commit``
names the checkout's commit when it is not a git work tree.

Their modules are imported with what is not installed stubbed in ``sys.modules`` (loguru,
tensorboardX, ray, d4rl, gym, aim, fire, sklearn, neorl; tianshou.data's ``Batch`` by the small
stand-in :class:`StubBatch`), the packages' ``__init__`` files skipped (they import environments),
and ``offlinerl.utils.env`` / ``offlinerl.evaluation.d4rl`` replaced by a synthetic task (obs 11,
act 3, max action 1) and a zero score. Their settings are their config files'. Data: synthetic
transitions; everything fp32 on the CPU. Each component of ours is built from a seed, its weights
copied into theirs, and both are fed the same batches and the same noise:

- ``dynamics``: EnsembleTransition + their _train_*_transition / _eval_*_transition /
  _select_best_indexes against GaussianEnsemble + _train_step / _member_mse / rank_elites, both
  directions, 1 and 10 steps on the same bootstrap batches (E, B): the loss (theirs minus the NLL
  constant 0.5·log 2π, which ours omits), every parameter, the hold-out MSE per member, the elites.
- ``cvae``: their VAE (cabi.py) + _train_*_vae against ConditionalVAE.loss + Adam, both
  directions, 1 and 10 steps; the reparameterisation noise is the global RNG seeded alike.
- ``imagination``: their train_bi_directional_model (one epoch) against our ``imagine`` (one
  round). Their draws are recorded (start rows and elite indexes from np.random.randint, the VAE
  latents from torch.randn, every elite's model noise from Normal.sample, drawn as
  loc + eps·scale) and replayed into ours through ``torch.randint`` / ``torch.randn`` in the
  order ours asks (the per-elite noise as eps[position, rows of that position]). Per direction,
  over the horizon's steps: actions, sampled other states and raw rewards, the double check's
  reconstruction and deviation (all rows), the admitted rows (as sets) and the stored
  transitions, rewards after the penalty included.
- ``td3_bc``, ``bcq``: their AlgoTrainer.train (one step per epoch, an evaluation callback that
  snapshots the networks) against our learner's ``update``, on the same η-mixed batches (their
  real count int(256·η) first, then imagined rows with done = 0): every loss and every parameter
  (networks and targets) after 1, 10 and 50 steps. TD3_BC's target-smoothing noise and BCQ's VAE
  noise come from the global RNG seeded alike; BCQ's candidate latents are drawn in their layout
  (n, B) and handed to ours as rows i·n + k. TD3_BC is also run with the two switches that make
  the cabi_code preset the authors' turned back, to show the harness sees what they change.
- ``settings`` rows count the config values of theirs that ours does not repeat.

Tolerance: a row passes when max |ours − theirs| ≤ rtol · max(1, scale), scale the largest
|value| of theirs. rtol = 1e-5 up to 10 steps and for the rollouts: two fp32 computations of the
same math differ in summation order (einsum against baddbmm, obs + delta against delta, two
critic optimisers against one), a few ulps per operation, ~1e-7 relative per layer, which a few
Adam steps grow by an order of magnitude or two; 1e-4 at 50 steps, where that rounding has
compounded through the critics' bootstrapped targets. The floor of 1 keeps quantities near zero
from being held to less than their inputs' rounding. Counts (elites, admitted rows, actor-update
steps, settings) must agree exactly.

Where a cvae or bcq row fails in fp32, that whole comparison runs again in fp64 (weights, data and
noise cast, the same code on both sides; rtol 1e-10, 1e-9 at 50 steps): a gap that vanishes there
is fp32 rounding, and the row reads "pass (fp64)" with both gaps in its notes. Their 750-wide ReLU
layers under Adam make such gaps: a pre-activation within an ulp of 0 takes the other branch on
one side, and Adam's step, normalised by the gradient's own size, moves that unit's weights by up
to lr. In the fp64 BCQ run ours takes γ rounded to fp32, as their loop casts done to fp32
(``.float()``), which keeps their γ·(1 − d) in fp32. IQL is not in the authors' code.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.machinery
import io
import itertools
import json
import math
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import torch
from torch import nn

from cabi_core import imagination
from cabi_core.agents.base import Batch
from cabi_core.agents.bcq import BCQ
from cabi_core.agents.bcq import PRESETS as BCQ_PRESETS
from cabi_core.agents.td3_bc import PRESETS as TD3_PRESETS
from cabi_core.agents.td3_bc import TD3BC, TD3BCConfig
from cabi_core.imagination import ImaginationConfig, ImaginationModels, imagine
from cabi_core.models.cvae import ConditionalVAE, CVAEConfig, RolloutPolicy
from cabi_core.models.dynamics import (
    DynamicsConfig,
    DynamicsModel,
    GaussianEnsemble,
    _make_optimiser,
    _member_mse,
    _train_step,
    make_training_pairs,
    rank_elites,
    split_holdout,
)
from cabi_core.training.mixing import split_counts
from cabi_core.transitions import Transitions

OBS, ACT, SEED = 11, 3, 0
TASK = "d4rl-synthetic-v0"
NLL_CONSTANT = 0.5 * math.log(2 * math.pi)
STUBBED = ("loguru", "tensorboardX", "ray", "d4rl", "gym", "aim", "fire", "sklearn", "neorl")
PACKAGES = (
    "offlinerl",
    "offlinerl.algo",
    "offlinerl.algo.modelbase",
    "offlinerl.algo.modelfree",
    "offlinerl.config",
    "offlinerl.config.algo",
    "offlinerl.evaluation",
    "offlinerl.utils",
    "offlinerl.utils.net",
    "offlinerl.utils.net.model",
)
Pairs = list[tuple[str, torch.Tensor, torch.Tensor]]  # (name, ours, theirs)


# ---- the authors' code, importable ---------------------------------------------------------------


class StubBatch:
    """What the authors' code uses of tianshou's Batch: named numpy or torch fields, attribute and
    item access, every field indexed by the same rows (index arrays of any shape, slices), and the
    in-place ``to_torch`` and ``cat_``."""

    def __init__(self, data: dict[str, Any] | None = None, **fields: Any) -> None:
        self.__dict__.update({**(data or {}), **fields})

    def __getitem__(self, index: Any) -> Any:
        if isinstance(index, str):
            return self.__dict__[index]
        return type(self)({k: v[index] for k, v in self.__dict__.items()})

    def __len__(self) -> int:
        return len(next(iter(self.__dict__.values())))

    @property
    def shape(self) -> list[int]:
        return [len(self)]

    def keys(self) -> list[str]:
        return list(self.__dict__)

    def to_torch(self, dtype: torch.dtype | None = None, device: str | torch.device = "cpu") -> None:
        for k, v in self.__dict__.items():
            self.__dict__[k] = _to_torch(v, dtype, device)

    def cat_(self, other: StubBatch) -> None:
        for k, v in self.__dict__.items():
            w = other[k]
            self.__dict__[k] = torch.cat([v, w]) if isinstance(v, torch.Tensor) else np.concatenate([v, w])


def _to_torch(x: Any, dtype: torch.dtype | None = None, device: str | torch.device = "cpu") -> Any:
    if isinstance(x, StubBatch):
        out = type(x)(dict(x.__dict__))
        out.to_torch(dtype, device)
        return out
    t = torch.as_tensor(x, device=device)
    return t if dtype is None else t.to(dtype)


def _to_torch_as(x: Any, y: torch.Tensor) -> Any:
    return _to_torch(x, y.dtype, y.device)


def _to_numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class _Anything:
    """A logger, writer or library whose every attribute is a no-op."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __getattr__(self, name: str) -> Callable[..., None]:
        return lambda *args, **kwargs: None


def _module(name: str, **attrs: Any) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.__dict__.update(attrs)
    mod.__spec__ = importlib.machinery.ModuleSpec(name, None, is_package="__path__" in attrs)
    if "__path__" in attrs:
        mod.__spec__.submodule_search_locations = attrs["__path__"]
    sys.modules[name] = mod
    return mod


@dataclass
class Authors:
    """The authors' modules and config values, imported from a checkout."""

    commit: str
    cabi: types.ModuleType
    td3: types.ModuleType
    bcq: types.ModuleType
    data: types.ModuleType
    configs: dict[str, dict[str, Any]]
    log_dir: str

    def args(self, config: str, **changes: Any) -> dict[str, Any]:
        """Their config file's values for the synthetic task on the CPU."""
        own = {"device": "cpu", "task": TASK, "obs_shape": None, "action_shape": None, "seed": SEED}
        return {**self.configs[config], **own, "log_dir": self.log_dir, **changes}

    def batch(
        self, t: Transitions, rows: np.ndarray | None = None, done: bool = True, dtype: torch.dtype = torch.float32
    ) -> Any:
        """Rows of ``t`` as their SampleBatch (rewards and dones as (N, 1), as their loader stores)."""
        idx: Any = slice(None) if rows is None else rows
        terminals = t.terminals[idx, None] if done else np.zeros_like(t.rewards[idx, None])
        fields = {
            "obs": t.observations[idx],
            "act": t.actions[idx],
            "rew": t.rewards[idx, None],
            "done": terminals,
            "obs_next": t.next_observations[idx],
        }
        kind = torch.empty(0, dtype=dtype).numpy().dtype
        return self.data.SampleBatch({k: v.astype(kind) for k, v in fields.items()})


def load_authors(root: Path, commit: str | None) -> Authors:
    for name in STUBBED:
        _module(name, logger=_Anything(), SummaryWriter=_Anything)
    _module("sklearn.preprocessing", MinMaxScaler=_Anything)
    _module("d4rl.infos", REF_MIN_SCORE={}, REF_MAX_SCORE={})
    _module("tianshou")
    _module("tianshou.data", Batch=StubBatch, to_torch=_to_torch, to_torch_as=_to_torch_as, to_numpy=_to_numpy)
    for name in PACKAGES:
        _module(name, __path__=[str(root / name.replace(".", "/"))])
    _module(
        "offlinerl.utils.env",
        get_env_shape=lambda task: (OBS, ACT),
        get_env_action_range=lambda task: (1.0, -1.0),
    )
    _module("offlinerl.evaluation.d4rl", d4rl_score=lambda task, reward: 0.0)
    configs = {
        name: {
            k: v
            for k, v in vars(importlib.import_module(f"offlinerl.config.algo.{name}")).items()
            if not k.startswith("_") and not isinstance(v, types.ModuleType) and not callable(v)
        }
        for name in ("cabi_config", "td3_bc_config", "bcq_config")
    }
    return Authors(
        commit or _git_commit(root),
        importlib.import_module("offlinerl.algo.modelbase.cabi"),
        importlib.import_module("offlinerl.algo.modelfree.td3_bc"),
        importlib.import_module("offlinerl.algo.modelfree.bcq"),
        importlib.import_module("offlinerl.utils.data"),
        configs,
        tempfile.mkdtemp(prefix="authors-logs-"),
    )


def _git_commit(root: Path) -> str:
    if not (root / ".git").exists():
        return "unknown (pass --commit)"
    out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=False)
    return out.stdout.strip() or "unknown"


# ---- shared pieces --------------------------------------------------------------------------------


@dataclass
class Row:
    component: str
    quantity: str
    steps: str
    max_abs_gap: float
    tolerance: float
    notes: str = ""
    expected: bool = False  # a deviation this row is meant to show
    fp64_gap: float | None = None  # the same comparison run in fp64, where the fp32 one failed
    fp64_tolerance: float | None = None

    @property
    def verdict(self) -> str:
        if self.max_abs_gap <= self.tolerance:
            return "pass"
        if self.fp64_gap is not None and self.fp64_tolerance is not None and self.fp64_gap <= self.fp64_tolerance:
            return "pass (fp64)"
        return "deviates (expected)" if self.expected else "FAIL"


def rtol_for(steps: int, dtype: torch.dtype = torch.float32) -> float:
    base = 1e-5 if dtype == torch.float32 else 1e-10
    return base if steps <= 10 else 10 * base


def confirmed_in_fp64(rows: list[Row], rerun: Callable[[torch.dtype], list[Row]]) -> list[Row]:
    """``rows``, where one fails, with the failing ones judged again by the same comparison in fp64:
    a gap that vanishes there (to fp64's tolerance) is fp32 rounding."""
    if all(r.verdict != "FAIL" for r in rows):
        return rows
    wide = {(r.component, r.quantity, r.steps): r for r in rerun(torch.float64)}
    for r in rows:
        w = wide.get((r.component, r.quantity, r.steps))
        if r.verdict != "FAIL" or w is None:
            continue
        r.fp64_gap, r.fp64_tolerance = w.max_abs_gap, w.tolerance
        note = (
            FP64_ROUNDING.format(gap=w.max_abs_gap, tol=w.tolerance)
            if r.verdict == "pass (fp64)"
            else f"fp64 gap {w.max_abs_gap:.2g} > {w.tolerance:.1g}: not rounding"
        )
        r.notes = "; ".join(n for n in (r.notes, note) if n)
    return rows


FP64_ROUNDING = (
    "fp32 rounding: in fp64 the gap is {gap:.2g} (tolerance {tol:.1g}); in fp32 it grows where a ReLU input "
    "within rounding of 0 takes the other branch on one side and Adam's normalised step then moves that "
    "unit's weights by up to lr"
)


def measured(
    component: str, quantity: str, steps: int | str, pairs: Sequence[tuple[Any, Any]], rtol: float, notes: str = ""
) -> Row:
    """The row of the largest |ours − theirs| over ``pairs`` of (ours, theirs) arrays."""
    gap, scale = 0.0, 0.0
    for ours, theirs in pairs:
        a, b = (np.asarray(_to_numpy(x), np.float64) for x in (ours, theirs))
        if a.shape != b.shape:
            return Row(
                component, quantity, str(steps), math.inf, 0.0, f"shapes differ: ours {a.shape}, theirs {b.shape}"
            )
        if a.size:
            gap, scale = max(gap, float(np.abs(a - b).max())), max(scale, float(np.abs(b).max()))
    return Row(component, quantity, str(steps), gap, rtol * max(1.0, scale), notes)


def real_rows_row(label: str, args: dict[str, Any], n_real: int) -> Row:
    """Their real rows per batch, int(batch · η), against our split."""
    ours = split_counts(args["real_data_ratio"], args["batch_size"])[0]
    return counted(
        label, "real rows per batch", "-", abs(ours - n_real), f"theirs int(256·{args['real_data_ratio']}) = {n_real}"
    )


def counted(component: str, quantity: str, steps: int | str, mismatches: int, notes: str = "") -> Row:
    return Row(component, quantity, str(steps), float(mismatches), 0.0, notes)


def settings_row(component: str, checks: dict[str, tuple[Any, Any]], notes: str = "") -> Row:
    """How many (ours, theirs) config values differ."""
    off = [f"{k}: ours {o}, theirs {t}" for k, (o, t) in checks.items() if not np.isclose(float(o), float(t))]
    return counted(component, "settings vs their config", "-", len(off), "; ".join(off) or notes)


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def linear_pairs(name: str, ours: nn.Module, theirs: nn.Module) -> Pairs:
    pairs: Pairs = []
    for i, (a, b) in enumerate(zip(linears(ours), linears(theirs), strict=True)):
        pairs += [(f"{name}.{i}.weight", a.weight, b.weight), (f"{name}.{i}.bias", a.bias, b.bias)]
    return pairs


@torch.no_grad()
def copy_into_theirs(pairs: Pairs) -> None:
    for _, ours, theirs in pairs:
        theirs.copy_(ours)


def param_row(
    component: str, quantity: str, steps: int, pairs: Pairs, dtype: torch.dtype = torch.float32, notes: str = ""
) -> Row:
    """The parameters' row; where it is over tolerance, its notes name the tensor of the largest gap."""
    row = measured(component, quantity, steps, [(o.detach(), t.detach()) for _, o, t in pairs], rtol_for(steps, dtype))
    if row.max_abs_gap > row.tolerance:
        name = max(pairs, key=lambda p: float((p[1] - p[2]).detach().abs().max()))[0]
        notes = "; ".join(n for n in (notes, f"largest at {name}") if n)
    row.notes = notes
    return row


@contextlib.contextmanager
def recorded_backward() -> Iterator[list[float]]:
    """Every loss ``backward`` is called on inside, in order."""
    losses: list[float] = []
    original = torch.Tensor.backward

    def backward(self: torch.Tensor, *args: Any, **kwargs: Any) -> None:
        losses.append(float(self.detach()))
        original(self, *args, **kwargs)

    with mock.patch.object(torch.Tensor, "backward", backward):
        yield losses


def synthetic(n: int, seed: int, terminals: bool = True) -> Transitions:
    """Smooth random dynamics: s' = s + 0.1 tanh([s, a] W) + noise, r = tanh(s_0 + Σa), 1 % terminals."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS))
    act = rng.uniform(-1, 1, size=(n, ACT))
    w = rng.normal(scale=0.3, size=(OBS + ACT, OBS))
    nxt = obs + 0.1 * np.tanh(np.concatenate([obs, act], 1) @ w) + 0.01 * rng.normal(size=(n, OBS))
    rew = np.tanh(obs[:, 0] + act.sum(1))
    done = (rng.uniform(size=n) < 0.01) if terminals else np.zeros(n)
    return Transitions(obs, act, rew, nxt, done)


# ---- 1. dynamics ensembles ------------------------------------------------------------------------


def dynamics_pairs(ours: GaussianEnsemble, theirs: nn.Module) -> Pairs:
    layers = [*zip(ours.hidden, theirs.backbones, strict=True), (ours.head, theirs.output_layer)]
    pairs: Pairs = []
    for i, (a, b) in enumerate(layers):
        pairs += [(f"layer{i}.weight", a.weight, b.weight), (f"layer{i}.bias", a.bias, b.bias)]
    return [
        *pairs,
        ("max_logstd", ours.max_logstd, theirs.max_logstd),
        ("min_logstd", ours.min_logstd, theirs.min_logstd),
    ]


def ensemble_from_ours(theirs: nn.Module, config: DynamicsConfig, seed: int) -> GaussianEnsemble:
    """A seeded GaussianEnsemble whose weights (and saved snapshots) ``theirs`` takes over."""
    torch.manual_seed(seed)
    ours = GaussianEnsemble(OBS + ACT, OBS + 1, config)
    copy_into_theirs(dynamics_pairs(ours, theirs))
    theirs.update_save(list(range(config.ensemble_size)))
    return ours


def compare_dynamics(a: Authors, data: Transitions) -> list[Row]:
    config = DynamicsConfig(precision="fp32", fused_adam=False)
    args = a.args("cabi_config")
    init = a.cabi.algo_init(args)
    trainer = a.cabi.AlgoTrainer(init, args)
    train, hold = split_holdout(data, config, seed=SEED)
    rows = [
        settings_row(
            "dynamics",
            {
                "ensemble_size": (config.ensemble_size, args["transition_init_num"]),
                "num_elites": (config.num_elites, args["transition_select_num"]),
                "hidden_layers": (config.hidden_layers, args["transition_layers"]),
                "hidden_units": (config.hidden_units, args["hidden_layer_size"]),
                "lr": (config.lr, args["transition_lr"]),
                "weight_decay": (config.weight_decay, init["forward_transition"]["opt"].defaults["weight_decay"]),
                "batch_size": (config.batch_size, args["transition_batch_size"]),
                "forward epochs": (config.epochs, args["forward_train_epoch"]),
                "backward epochs (their counter runs on from the forward loop)": (
                    config.epochs,
                    args["backward_train_epoch"] - args["forward_train_epoch"],
                ),
                "hold-out rows": (len(hold), min(int(len(data) * 0.2) + 1, 1000)),
                "lr_decay": (config.lr_decay, trainer.forward_transition_optim_secheduler.gamma),
                "logstd_bound_penalty (their 0.01, in code)": (config.logstd_bound_penalty, 0.01),
                "normalize_inputs (theirs: none)": (config.normalize_inputs, False),
                "loss_form is authors": (config.loss_form == "authors", True),
            },
        )
    ]
    bootstrap = np.random.default_rng(SEED).integers(len(train), size=(config.ensemble_size, len(train)))
    for j, direction in enumerate(("forward", "backward")):
        theirs, their_opt = init[f"{direction}_transition"]["net"], init[f"{direction}_transition"]["opt"]
        their_step = getattr(trainer, f"_train_{direction}_transition")
        their_eval = getattr(trainer, f"_eval_{direction}_transition")
        ours = ensemble_from_ours(theirs, config, SEED + j)
        our_opt = _make_optimiser(ours, config)
        x, y = make_training_pairs(train, direction)
        xh, yh = make_training_pairs(hold, direction)
        their_train, their_hold = a.batch(train), a.batch(hold)
        losses: list[tuple[float, float]] = []
        component = f"dynamics {direction}"
        for step in range(1, 11):
            cols = bootstrap[:, (step - 1) * config.batch_size : step * config.batch_size]
            with recorded_backward() as their_loss:
                their_step(theirs, their_train[cols], their_opt)
            idx = torch.as_tensor(cols)
            losses.append((_train_step(ours, our_opt, x[idx], y[idx], config, "fp32"), their_loss[0] - NLL_CONSTANT))
            if step not in (1, 10):
                continue
            our_mse = _member_mse(ours, xh, yh)
            their_mse = [float(v) for v in their_eval(theirs, their_hold)]
            our_elites = rank_elites(our_mse, config.num_elites)
            their_elites = trainer._select_best_indexes(their_mse, n=config.num_elites)
            rows += [
                measured(component, "loss (theirs − 0.5·log 2π)", step, losses, rtol_for(step)),
                param_row(component, "parameters (all, incl. log-std bounds)", step, dynamics_pairs(ours, theirs)),
                measured(component, "hold-out MSE per member", step, [(our_mse, their_mse)], rtol_for(step)),
                counted(
                    component,
                    "elites (positions that differ)",
                    step,
                    sum(o != t for o, t in zip(our_elites, their_elites, strict=True)),
                    f"ours {our_elites}, theirs {their_elites}",
                ),
            ]
    return rows


# ---- 2. CVAE rollout policies ---------------------------------------------------------------------


def cvae_pairs(ours: ConditionalVAE, theirs: nn.Module) -> Pairs:
    """Their encoder's separate mean and log_std heads are the two halves of our encoder's last layer."""
    enc, dec, half = linears(ours.encoder), linears(ours.decoder), ours.latent_dim
    head = enc[-1]
    pairs: Pairs = []
    for name, layer in (("e1", enc[0]), ("e2", enc[1]), ("d1", dec[0]), ("d2", dec[1]), ("d3", dec[2])):
        pairs += [(f"{name}.weight", layer.weight, getattr(theirs, name).weight)]
        pairs += [(f"{name}.bias", layer.bias, getattr(theirs, name).bias)]
    for name, part in (("mean", slice(None, half)), ("log_std", slice(half, None))):
        pairs += [(f"{name}.weight", head.weight[part], getattr(theirs, name).weight)]
        pairs += [(f"{name}.bias", head.bias[part], getattr(theirs, name).bias)]
    return pairs


def cvae_from_ours(theirs: nn.Module, seed: int) -> ConditionalVAE:
    torch.manual_seed(seed)
    ours = ConditionalVAE(OBS, ACT, np.ones(ACT, np.float32), CVAEConfig())
    copy_into_theirs(cvae_pairs(ours, theirs))
    return ours


def compare_cvae(a: Authors, data: Transitions, dtype: torch.dtype = torch.float32) -> list[Row]:
    config = CVAEConfig()
    args = a.args("cabi_config")
    init = a.cabi.algo_init(args)
    trainer = a.cabi.AlgoTrainer(init, args)
    rows = [
        settings_row(
            "cvae",
            {
                "lr": (config.lr, init["fvae"]["opt"].defaults["lr"]),
                "batch_size": (config.batch_size, args["transition_batch_size"]),
                "max_steps": (config.max_steps, args["vae_train_epoch"]),
                "hidden_units": (config.hidden_units, init["fvae"]["net"].e1.out_features),
                "latent_dim / act_dim": (config.latent_factor, init["fvae"]["net"].latent_dim / ACT),
                "kl_weight (their 0.5, in code)": (config.kl_weight, 0.5),
                "latent_clip (their 0.5, in code)": (config.latent_clip, 0.5),
                "log_std_min (their -4, in code)": (config.log_std_min, -4),
                "log_std_max (their 15, in code)": (config.log_std_max, 15),
            },
        )
    ]
    batches = np.random.default_rng(SEED).integers(len(data), size=(10, config.batch_size))
    for j, (direction, key) in enumerate((("forward", "fvae"), ("backward", "bvae"))):
        theirs, their_opt = init[key]["net"], init[key]["opt"]
        their_step = getattr(trainer, f"_train_{direction}_vae")
        ours = cvae_from_ours(theirs, SEED + j).to(dtype)
        theirs.to(dtype)
        our_opt = torch.optim.Adam(ours.parameters(), lr=config.lr)
        cond = torch.as_tensor(data.observations if direction == "forward" else data.next_observations, dtype=dtype)
        actions = torch.as_tensor(data.actions, dtype=dtype)
        losses: list[tuple[float, float]] = []
        for step, cols in enumerate(batches, start=1):
            torch.manual_seed(SEED + step)
            with recorded_backward() as their_loss:
                their_step(a.batch(data, cols, dtype=dtype), theirs, their_opt)
            torch.manual_seed(SEED + step)
            loss, _ = ours.loss(cond[cols], actions[cols], config.kl_weight)
            our_opt.zero_grad(set_to_none=True)
            loss.backward()
            our_opt.step()
            losses.append((float(loss.detach()), their_loss[0]))
            if step in (1, 10):
                rows += [
                    measured(f"cvae {direction}", "loss (recon + 0.5·KL)", step, losses, rtol_for(step, dtype)),
                    param_row(
                        f"cvae {direction}", "parameters (encoder heads split)", step, cvae_pairs(ours, theirs), dtype
                    ),
                ]
    return rows


# ---- 3. imagination -------------------------------------------------------------------------------


class ReplayError(RuntimeError):
    """Ours asked for a random draw theirs did not make at that point."""


@dataclass
class TheirDraws:
    """What their rollout drew and computed, in call order."""

    randint: list[np.ndarray] = field(default_factory=list)
    latents: list[torch.Tensor] = field(default_factory=list)
    eps: list[torch.Tensor] = field(default_factory=list)
    samples: list[torch.Tensor] = field(default_factory=list)
    actions: list[torch.Tensor] = field(default_factory=list)
    topk: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)


@dataclass
class OurDraws:
    samples: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)  # (state, reward), in call order
    actions: list[torch.Tensor] = field(default_factory=list)
    kept: list[tuple[torch.Tensor | None, torch.Tensor]] = field(default_factory=list)  # score, rows


@dataclass(frozen=True)
class Setting:
    horizon: int
    top_k: float
    uncertainty: str = "disagreement"
    all_rows: bool = True  # compare every per-row quantity, not only what is stored

    @property
    def label(self) -> str:
        return f"imagination H={self.horizon} k={self.top_k:.0%} {self.uncertainty}"


ROLLOUT_BATCH = 2000
SETTINGS = (
    Setting(1, 0.2),
    Setting(3, 0.2),
    Setting(1, 1.0, all_rows=False),
    Setting(1, 1.0, "aleatoric", all_rows=False),
)


def run_theirs(a: Authors, trainer: Any, buffer: Any, s: Setting) -> tuple[TheirDraws, Any]:
    d = TheirDraws()
    randint, randn, topk, decode = np.random.randint, torch.randn, torch.topk, a.cabi.VAE.decode

    def rec_randint(*args: Any, **kwargs: Any) -> Any:
        out = randint(*args, **kwargs)
        d.randint.append(np.asarray(out))
        return out

    def rec_randn(*args: Any, **kwargs: Any) -> torch.Tensor:
        out = randn(*args, **kwargs)
        d.latents.append(out.clone())
        return out

    def rec_sample(dist: torch.distributions.Normal, sample_shape: Sequence[int] = ()) -> torch.Tensor:
        shape = dist._extended_shape(torch.Size(sample_shape))
        eps = randn(shape, dtype=dist.loc.dtype)
        out = dist.loc.expand(shape) + eps * dist.scale.expand(shape)
        d.eps.append(eps)
        d.samples.append(out)
        return out

    def rec_topk(x: torch.Tensor, k: int, *args: Any, **kwargs: Any) -> Any:
        out = topk(x, k, *args, **kwargs)
        d.topk.append((x.clone(), out.indices.clone()))
        return out

    def rec_decode(vae: nn.Module, state: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        out = decode(vae, state, z)
        d.actions.append(out.clone())
        return out

    trainer.args.update(
        model_epoch=1,
        horizon=s.horizon,
        data_collection_per_epoch=ROLLOUT_BATCH,
        top_k=s.top_k,
        rew_penalty=3.0,
        uncertainty_mode=s.uncertainty,
        buffer_size=1e8,
    )
    np.random.seed(SEED)
    torch.manual_seed(SEED)
    with (
        mock.patch.object(np.random, "randint", rec_randint),
        mock.patch.object(torch, "randn", rec_randn),
        mock.patch.object(torch, "topk", rec_topk),
        mock.patch.object(torch.distributions.Normal, "sample", rec_sample),
        mock.patch.object(a.cabi.VAE, "decode", rec_decode),
        contextlib.redirect_stdout(io.StringIO()),
    ):
        out = trainer.train_bi_directional_model(
            buffer, buffer, trainer.forward_transition, trainer.backward_transition, trainer.fvae, trainer.bvae
        )
    return d, out.data


class Replay:
    """``torch.randn`` / ``torch.randint`` handing out their draws in the order ours asks for them."""

    def __init__(self, randn: list[torch.Tensor], randint: list[torch.Tensor]) -> None:
        self.queues = {"randn": randn, "randint": randint}

    def _next(self, what: str, shape: tuple[int, ...]) -> torch.Tensor:
        queue = self.queues[what]
        if not queue:
            raise ReplayError(f"ours asked for one {what}{shape} more than theirs drew")
        out = queue.pop(0)
        if tuple(out.shape) != shape:
            raise ReplayError(f"ours asked for {what}{shape} where theirs drew {tuple(out.shape)}")
        return out.clone()

    def randn(self, *size: Any, **kwargs: Any) -> torch.Tensor:
        shape = tuple(size[0]) if len(size) == 1 and not isinstance(size[0], int) else tuple(size)
        return self._next("randn", shape).to(kwargs.get("dtype") or torch.float32)

    def randint(self, high: int, size: Sequence[int], **kwargs: Any) -> torch.Tensor:
        out = self._next("randint", tuple(size))
        if len(out) and int(out.max()) >= high:
            raise ReplayError(f"their draw reaches {int(out.max())}, ours asked for values below {high}")
        return out.long()

    def left(self) -> int:
        return sum(len(q) for q in self.queues.values())


def replay_for(d: TheirDraws, horizon: int, num_elites: int) -> Replay:
    """Their draws in our order: per direction the start rows, then per step the latents, the
    elite positions, and each model's noise position by position on that position's rows."""
    randn, randint = [], []
    for j in range(2):
        randint.append(torch.as_tensor(d.randint[j * (horizon + 1)]))
        for t in range(horizon):
            positions = torch.as_tensor(d.randint[j * (horizon + 1) + 1 + t])
            randint.append(positions)
            randn.append(d.latents[j * horizon + t])
            for eps in d.eps[2 * (j * horizon + t) : 2 * (j * horizon + t) + 2]:
                for pos in range(num_elites):
                    rows = (positions == pos).nonzero(as_tuple=True)[0]
                    if len(rows):
                        randn.append(eps[pos, rows])
    return Replay(randn, randint)


def run_ours(data: Transitions, models: ImaginationModels, s: Setting, replay: Replay) -> tuple[OurDraws, Transitions]:
    d = OurDraws()
    sample, policy_sample, keep_smallest = DynamicsModel.sample, RolloutPolicy.sample, imagination.keep_smallest

    def rec_sample(model: DynamicsModel, *args: Any, **kwargs: Any) -> tuple[torch.Tensor, torch.Tensor]:
        out = sample(model, *args, **kwargs)
        d.samples.append(out)
        return out

    def rec_policy(policy: RolloutPolicy, *args: Any, **kwargs: Any) -> torch.Tensor:
        out = policy_sample(policy, *args, **kwargs)
        d.actions.append(out)
        return out

    def rec_keep(score: torch.Tensor | None, keep: int, n: int) -> torch.Tensor:
        rows = keep_smallest(score, keep, n)
        d.kept.append((score, rows))
        return rows

    fields = ImaginationConfig.model_fields
    config = ImaginationConfig(
        method="cabi",
        keep_percent=round(100 * s.top_k, 6),
        forward_horizon=s.horizon,
        backward_horizon=s.horizon,
        rollout_batch=ROLLOUT_BATCH,
        rounds=1,
        capacity=10**8,
        reward_penalty=3.0,
        **({"uncertainty": s.uncertainty} if "uncertainty" in fields else {}),
    )
    with (
        mock.patch.object(torch, "randn", replay.randn),
        mock.patch.object(torch, "randint", replay.randint),
        mock.patch.object(DynamicsModel, "sample", rec_sample),
        mock.patch.object(RolloutPolicy, "sample", rec_policy),
        mock.patch.object(imagination, "keep_smallest", rec_keep),
    ):
        out = imagine(data, models, config, seed=SEED)
    if replay.left():
        raise ReplayError(f"ours left {replay.left()} of their draws unused")
    return d, out


def build_rollout_models(a: Authors, data: Transitions) -> tuple[Any, ImaginationModels, list[list[int]]]:
    """Their trainer and our models with the same weights; elites = our ranking on a hold-out."""
    config = DynamicsConfig(precision="fp32", fused_adam=False)
    args = a.args("cabi_config")
    init = a.cabi.algo_init(args)
    trainer = a.cabi.AlgoTrainer(init, args)
    _, hold = split_holdout(data, config, seed=SEED)
    dynamics, policies, elites = [], [], []
    for j, direction in enumerate(("forward", "backward")):
        theirs = init[f"{direction}_transition"]["net"]
        net = ensemble_from_ours(theirs, config, SEED + 10 + j).eval()
        chosen = rank_elites(_member_mse(net, *make_training_pairs(hold, direction)), config.num_elites)
        theirs.set_select(chosen)
        dynamics.append(DynamicsModel(direction, OBS, ACT, config, net, chosen))
        vae = cvae_from_ours(init["fvae" if j == 0 else "bvae"]["net"], SEED + 20 + j).eval()
        policies.append(RolloutPolicy(direction, CVAEConfig(), vae))
        elites.append(chosen)
    return trainer, ImaginationModels(dynamics[0], dynamics[1], policies[0], policies[1]), elites


def compare_imagination(a: Authors, data: Transitions) -> list[Row]:
    trainer, models, elites = build_rollout_models(a, data)
    buffer = a.batch(data)
    defaults = ImaginationConfig()
    args = trainer.args
    rows = [
        settings_row(
            "imagination",
            {
                "keep_percent / 100": (defaults.keep_percent / 100, args["top_k"]),
                "rollout_batch": (defaults.rollout_batch, args["data_collection_per_epoch"]),
                "rounds": (defaults.rounds, args["model_epoch"]),
                "capacity": (defaults.capacity, args["buffer_size"]),
                "forward_horizon": (defaults.forward_horizon, args["horizon"]),
                "backward_horizon": (defaults.backward_horizon, args["horizon"]),
                "reward_penalty": (defaults.reward_penalty, args["rew_penalty"]),
                "uncertainty is theirs": (getattr(defaults, "uncertainty", "-") == args["uncertainty_mode"], 1),
            },
            f"elites (their set_select): forward {elites[0]}, backward {elites[1]}",
        )
    ]
    for s in SETTINGS:
        theirs, stored = run_theirs(a, trainer, buffer, s)
        try:
            ours, out = run_ours(data, models, s, replay_for(theirs, s.horizon, len(elites[0])))
        except ReplayError as err:
            rows.append(counted(s.label, "noise replay", s.horizon, 1, str(err)))
            continue
        rows += rollout_rows(s, theirs, stored, ours, out)
    return rows


def rollout_rows(s: Setting, theirs: TheirDraws, stored: Any, ours: OurDraws, out: Transitions) -> list[Row]:
    h, arange, k = s.horizon, torch.arange(ROLLOUT_BATCH), int(s.top_k * ROLLOUT_BATCH)
    rows = []
    for j, (direction, other) in enumerate((("forward", "next state"), ("backward", "previous state"))):
        per: dict[str, list[tuple[Any, Any]]] = {}
        mismatched = 0
        for t in range(h):
            seg = j * h + t
            picks = torch.as_tensor(theirs.randint[j * (h + 1) + 1 + t])
            model, check = theirs.samples[2 * seg], theirs.samples[2 * seg + 1]
            (our_other, our_reward), (our_recon, _) = ours.samples[2 * seg], ours.samples[2 * seg + 1]
            score, our_rows = ours.kept[seg]
            their_score, their_rows = theirs.topk[seg]
            per.setdefault("action", []).append((ours.actions[seg], theirs.actions[seg]))
            per.setdefault(f"sampled {other}", []).append((our_other, model[picks, arange, :-1]))
            per.setdefault("sampled reward, before the penalty", []).append((our_reward, model[picks, arange, -1]))
            per.setdefault("double-check reconstruction", []).append((our_recon, check[picks, arange, :-1]))
            if score is not None:
                per.setdefault("double-check deviation", []).append((score, -their_score))
            ours_set, theirs_set = set(our_rows.tolist()), set(their_rows.tolist())
            mismatched += len(ours_set ^ theirs_set)
            common = sorted(ours_set & theirs_set)
            mine = out.take((out.extras["direction"] == j) & (out.extras["step"] == t + 1))
            at_ours = {r: i for i, r in enumerate(our_rows.tolist())}
            at_theirs = {r: seg * k + i for i, r in enumerate(their_rows.tolist())}
            oi, ti = [at_ours[r] for r in common], [at_theirs[r] for r in common]
            per.setdefault("stored reward, after the penalty", []).append((mine.rewards[oi], stored.rew[ti, 0]))
            per.setdefault("stored s, a, s', done", []).extend(
                [
                    (mine.observations[oi], stored.obs[ti]),
                    (mine.actions[oi], stored.act[ti]),
                    (mine.next_observations[oi], stored.obs_next[ti]),
                    (mine.terminals[oi], stored.done[ti, 0]),
                ]
            )
        component = f"{s.label} {direction}"
        wanted = per if s.all_rows else {q: v for q, v in per.items() if q.startswith("stored")}
        rows += [measured(component, q, h, pairs, 1e-5, ROLLOUT_NOTES.get(q, "")) for q, pairs in wanted.items()]
        rows.append(
            counted(component, "admitted rows (symmetric difference)", h, mismatched, f"{k} of {ROLLOUT_BATCH} a step")
        )
    return rows


ROLLOUT_NOTES = {
    "action": "all rows",
    "double-check deviation": "mean_d (anchor − reconstruction)², all rows",
    "stored reward, after the penalty": "the rows both admitted (every row at k = 100 %)",
}


# ---- 4, 5. the learners ---------------------------------------------------------------------------


def batch_rows(
    n_real: int, n_imagined: int, real: int, imagined: int, steps: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(SEED)
    return [(rng.integers(n_real, size=real), rng.integers(n_imagined, size=imagined)) for _ in range(steps)]


def our_batch(
    real: Transitions, imagined: Transitions, rows: tuple[np.ndarray, np.ndarray], dtype: torch.dtype = torch.float32
) -> Batch:
    """Real rows, then imagined rows with done = 0."""
    a, b = Batch.from_transitions(real.take(rows[0])), Batch.from_transitions(imagined.take(rows[1]))
    zeros = torch.zeros_like(b.terminals)
    pairs = zip(vars(a).values(), [*list(vars(b).values())[:-1], zeros], strict=True)
    return Batch(*(torch.cat([x, y]).to(dtype) for x, y in pairs))


class ScriptedBuffer:
    """Hands out fixed batches where their training loop samples; ``obs`` is the whole data set."""

    def __init__(self, batches: list[Any], obs: np.ndarray) -> None:
        self.batches, self.obs = batches, obs

    def sample(self, batch_size: int, proportional: Any = None) -> Any:
        batch = self.batches.pop(0)
        if len(batch) != batch_size:
            raise ValueError(f"their loop asked for {batch_size} rows, the script holds {len(batch)}")
        return batch


def snapshot(obj: Any, names: Sequence[str]) -> dict[str, list[torch.Tensor]]:
    return {n: [p.detach().clone() for m in linears(getattr(obj, n)) for p in (m.weight, m.bias)] for n in names}


def snapshot_pairs(
    ours: dict[str, list[torch.Tensor]], theirs: dict[str, list[torch.Tensor]], names: dict[str, str]
) -> Pairs:
    return [
        (f"{o}.{i // 2}.{('weight', 'bias')[i % 2]}", a, b)
        for o, t in names.items()
        for i, (a, b) in enumerate(zip(ours[o], theirs[t], strict=True))
    ]


def run_authors_learner(
    trainer: Any,
    a: Authors,
    real: Transitions,
    imagined: Transitions,
    rows: list[tuple[np.ndarray, np.ndarray]],
    names: Sequence[str],
    checkpoints: Sequence[int],
    dtype: torch.dtype = torch.float32,
) -> dict[int, dict[str, list[torch.Tensor]]]:
    """Their ``train`` for len(rows) epochs of one step; the networks after each checkpoint step."""
    snaps: dict[int, dict[str, list[torch.Tensor]]] = {}
    steps_done = itertools.count(1)  # an epoch is one step

    def callback(policy: Any, epoch: int, *args: Any, **kwargs: Any) -> dict[str, float]:
        step = next(steps_done)
        if step in checkpoints:
            snaps[step] = snapshot(trainer, names)
        return {"Reward_Mean_Env": 0.0}

    train_buffer = ScriptedBuffer([a.batch(real, r, dtype=dtype) for r, _ in rows], real.observations)
    model_buffer = ScriptedBuffer([a.batch(imagined, i, False, dtype) for _, i in rows], imagined.observations)
    torch.manual_seed(SEED)
    trainer.train(train_buffer, model_buffer, callback)
    return snaps


TD3_NAMES = ("actor", "critic1", "critic2", "actor_target", "critic1_target", "critic2_target")
TD3_GROUPS = {"actor": ("actor",), "critics": ("critic1", "critic2"), "targets": TD3_NAMES[3:]}


def compare_td3(
    a: Authors,
    real: Transitions,
    imagined: Transitions,
    config: TD3BCConfig,
    label: str,
    checkpoints: Sequence[int],
    expected: str = "",
) -> list[Row]:
    """Their TD3_BC and ours with ``config``; ``expected`` explains the gaps a changed config is meant to make."""
    steps = max(checkpoints)
    args = a.args("td3_bc_config", max_epoch=steps, steps_per_epoch=1)
    init = a.td3.algo_init(args)
    torch.manual_seed(SEED)
    ours = TD3BC(OBS, ACT, config)
    ours.prepare(real)
    for name in TD3_NAMES[:3]:
        copy_into_theirs(linear_pairs(name, getattr(ours, name), init[name]["net"]))
    trainer = a.td3.AlgoTrainer(init, args)
    n_real = int(args["batch_size"] * args["real_data_ratio"])
    rows_of = batch_rows(len(real), len(imagined), n_real, args["batch_size"] - n_real, steps)

    their_losses: list[list[float]] = []
    stats: dict[str, torch.Tensor] = {}
    their_train = trainer._train

    def train_step(batch: Any, mean: torch.Tensor, std: torch.Tensor) -> None:
        stats.update(mean=mean, std=std)
        with recorded_backward() as losses:
            their_train(batch, mean, std)
        their_losses.append(losses)

    trainer._train = train_step
    their_snaps = run_authors_learner(trainer, a, real, imagined, rows_of, TD3_NAMES, checkpoints)

    torch.manual_seed(SEED)
    our_losses: list[dict[str, float]] = []
    our_snaps = {}
    for step, r in enumerate(rows_of, start=1):
        our_losses.append({k: float(v) for k, v in ours.update(our_batch(real, imagined, r)).items()})
        if step in checkpoints:
            our_snaps[step] = snapshot(ours, TD3_NAMES)

    rows = [
        measured(
            label, "state mean", "-", [(ours.obs_mean, stats["mean"][0])], 1e-5, "theirs torch.mean over the real obs"
        ),
        measured(
            label,
            "state std + eps",
            "-",
            [(ours.obs_std, stats["std"][0] + 0.001)],
            1e-5,
            "theirs torch.std (ddof 1) + 0.001",
        ),
        real_rows_row(label, args, n_real),
    ]
    for step in checkpoints:
        theirs_actor = {s for s, losses in enumerate(their_losses[:step], 1) if len(losses) == 3}
        ours_actor = {s for s, m in enumerate(our_losses[:step], 1) if "actor_loss" in m}
        both = sorted(theirs_actor & ours_actor)
        critic = [(m["critic_loss"], t[0] + t[1]) for m, t in zip(our_losses[:step], their_losses[:step], strict=True)]
        actor = [(our_losses[s - 1]["actor_loss"], their_losses[s - 1][2]) for s in both]
        rows += [
            counted(
                label,
                "actor-update steps (symmetric difference)",
                step,
                len(theirs_actor ^ ours_actor),
                f"theirs {_first(theirs_actor)}, ours {_first(ours_actor)}",
            ),
            measured(label, "critic loss (Q1 + Q2 MSE)", step, critic, rtol_for(step)),
            measured(
                label,
                "actor loss (−λ·Q + BC)",
                step,
                actor,
                rtol_for(step),
                f"on the {len(both)} steps both update the actor",
            ),
        ]
        for group, names in TD3_GROUPS.items():
            pairs = snapshot_pairs(our_snaps[step], their_snaps[step], {n: n for n in names})
            rows.append(param_row(label, f"parameters ({group})", step, pairs))
    for row in rows:
        row.expected = bool(expected)
        if expected and row.max_abs_gap > row.tolerance:
            row.notes = "; ".join(n for n in (row.notes, expected) if n)
    return rows


def _first(steps: set[int], n: int = 4) -> str:
    return "{" + ", ".join(map(str, sorted(steps)[:n])) + (", …}" if len(steps) > n else "}")


SWITCHES = (
    (
        "actor_on_first_step",
        False,
        "expected: the actor on steps 2, 4, … (CORL: counter after increment % 2) where theirs "
        "updates on 1, 3, … (td3_bc.py: `_n_train_steps_total % 2 == 0` before the increment)",
    ),
    (
        "state_std_ddof",
        0,
        "expected: the population std (numpy, ddof 0) where theirs takes torch.std (ddof 1) in td3_bc.py train()",
    ),
)


def td3_rows(a: Authors, real: Transitions, imagined: Transitions) -> list[Row]:
    config = TD3_PRESETS["cabi_code"]
    theirs = a.args("td3_bc_config")
    rows = [
        settings_row(
            "td3_bc",
            {
                "hidden layers": (config.n_hidden, theirs["layer_num"] + 1),
                "hidden_dim": (config.hidden_dim, theirs["hidden_layer_size"]),
                "alpha": (config.alpha, theirs["alpha"]),
                "policy_noise": (config.policy_noise, theirs["policy_noise"]),
                "noise_clip": (config.noise_clip, theirs["noise_clip"]),
                "actor_lr": (config.actor_lr, theirs["actor_lr"]),
                "critic_lr": (config.critic_lr, theirs["critic_lr"]),
                "discount": (config.discount, theirs["discount"]),
                "tau": (config.tau, theirs["soft_target_tau"]),
                "normalize_states": (config.normalize_states, theirs["normalize"]),
                "policy_freq (their 2, in code)": (config.policy_freq, 2),
                "actor_on_first_step": (getattr(config, "actor_on_first_step", False), True),
                "state_std_ddof": (getattr(config, "state_std_ddof", 0), 1),
            },
        ),
        *compare_td3(a, real, imagined, config, "td3_bc cabi_code", (1, 10, 50)),
    ]
    for name, value, why in SWITCHES:
        if name in type(config).model_fields and getattr(config, name) != value:
            changed = config.model_copy(update={name: value})
            rows += compare_td3(a, real, imagined, changed, f"td3_bc {name}={value}", (10,), why)
    return rows


BCQ_NAMES = {
    "vae": "vae",
    "actor": "jitter",
    "critic1": "q1",
    "critic2": "q2",
    "actor_target": "jitter_target",
    "critic1_target": "target_q1",
    "critic2_target": "target_q2",
}
BCQ_GROUPS = {
    "vae": ("vae",),
    "perturbation": ("actor",),
    "critics": ("critic1", "critic2"),
    "targets": ("actor_target", "critic1_target", "critic2_target"),
}


@contextlib.contextmanager
def their_candidate_layout(batch: int, n: int, latent: int) -> Iterator[None]:
    """Our (B·n, L) candidate latents drawn as theirs, (n, B, L), and laid out as our rows i·n + k."""
    randn = torch.randn

    def draw(*size: Any, **kwargs: Any) -> torch.Tensor:
        if tuple(size) == (batch * n, latent):
            return randn(n, batch, latent, **kwargs).transpose(0, 1).reshape(batch * n, latent)
        return randn(*size, **kwargs)

    with mock.patch.object(torch, "randn", draw):
        yield


def bcq_rows(a: Authors, real: Transitions, imagined: Transitions, dtype: torch.dtype = torch.float32) -> list[Row]:
    checkpoints = (1, 10, 50)
    steps = max(checkpoints)
    config = BCQ_PRESETS["cabi_code"]
    if dtype != torch.float32:  # their loop casts done to fp32 (.float()), so their γ·(1 − d) stays fp32
        config = config.model_copy(update={"discount": float(np.float32(config.discount))})
    args = a.args("bcq_config", max_epoch=steps, steps_per_epoch=1)
    init = a.bcq.algo_init(args)
    torch.manual_seed(SEED)
    ours = BCQ(OBS, ACT, config)
    q1, q2 = init["critic"]["net"]
    for name, theirs in (
        ("vae", init["vae"]["net"]),
        ("actor", init["jitter"]["net"]),
        ("critic1", q1),
        ("critic2", q2),
    ):
        copy_into_theirs(linear_pairs(name, getattr(ours, name), theirs))
        theirs.to(dtype)
    for module in ours.modules().values():
        module.to(dtype)
    trainer = a.bcq.AlgoTrainer(init, args)
    n_real = int(args["batch_size"] * args["real_data_ratio"])
    rows_of = batch_rows(len(real), len(imagined), n_real, args["batch_size"] - n_real, steps)

    with recorded_backward() as flat:
        their_snaps = run_authors_learner(
            trainer, a, real, imagined, rows_of, tuple(BCQ_NAMES.values()), checkpoints, dtype
        )
    their_losses = [flat[i : i + 3] for i in range(0, len(flat), 3)]  # vae, critic, perturbation

    torch.manual_seed(SEED)
    our_losses, our_snaps = [], {}
    with their_candidate_layout(args["batch_size"], config.n_target_samples, ours.vae.latent_dim):
        for step, r in enumerate(rows_of, start=1):
            m = ours.update(our_batch(real, imagined, r, dtype))
            our_losses.append([float(m["vae_loss"]), float(m["critic_loss"]), float(m["actor_loss"])])
            if step in checkpoints:
                our_snaps[step] = snapshot(ours, tuple(BCQ_NAMES))

    label = "bcq cabi_code"
    rows = [
        settings_row(
            "bcq",
            {
                "phi": (config.phi, args["phi"]),
                "lmbda": (config.lmbda, args["lam"]),
                "vae_hidden": (config.vae_hidden[0], args["vae_features"]),
                "vae layers": (len(config.vae_hidden), args["vae_layers"]),
                "actor_hidden": (config.actor_hidden[0], args["jitter_features"]),
                "actor layers": (len(config.actor_hidden), args["jitter_layers"]),
                "critic_hidden": (config.critic_hidden[0], args["value_features"]),
                "critic layers": (len(config.critic_hidden), args["value_layers"]),
                "vae_lr": (config.vae_lr, args["vae_lr"]),
                "actor_lr": (config.actor_lr, args["jitter_lr"]),
                "critic_lr": (config.critic_lr, args["critic_lr"]),
                "kl_weight": (config.kl_weight, args["kl_coef"]),
                "discount": (config.discount, args["gamma"]),
                "tau": (config.tau, args["soft_target_tau"]),
                "normalize_states": (config.normalize_states, False),
            },
        ),
        real_rows_row(label, args, n_real),
    ]
    for step in checkpoints:
        for i, quantity in enumerate(
            ("VAE loss (recon + KL, sums over dims)", "critic loss", "perturbation loss (−Q1)")
        ):
            pairs = [(o[i], t[i]) for o, t in zip(our_losses[:step], their_losses[:step], strict=True)]
            rows.append(measured(label, quantity, step, pairs, rtol_for(step, dtype)))
        for group, names in BCQ_GROUPS.items():
            pairs = snapshot_pairs(our_snaps[step], their_snaps[step], {n: BCQ_NAMES[n] for n in names})
            rows.append(param_row(label, f"parameters ({group})", step, pairs, dtype))
    return rows


# ---- report ---------------------------------------------------------------------------------------

COLUMNS = ("component", "quantity", "steps", "max_abs_gap", "tolerance", "verdict", "notes")


def markdown(rows: Sequence[Row]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        cells = (r.component, r.quantity, r.steps, f"{r.max_abs_gap:.3g}", f"{r.tolerance:.2g}", r.verdict, r.notes)
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--authors", type=Path, required=True, help="a checkout of dmksjfl/CABI")
    parser.add_argument("--commit", help="the checkout's commit, when it is not a git work tree")
    parser.add_argument("--out", type=Path, help="write the table here (markdown, or JSON for .json)")
    opts = parser.parse_args()
    start = time.perf_counter()
    authors = load_authors(opts.authors.resolve(), opts.commit)
    real, imagined = synthetic(4000, SEED), synthetic(3000, SEED + 1, terminals=False)
    rows = [
        *compare_dynamics(authors, real),
        *confirmed_in_fp64(compare_cvae(authors, real), lambda dtype: compare_cvae(authors, real, dtype)),
        *compare_imagination(authors, real),
        *td3_rows(authors, real, imagined),
        *confirmed_in_fp64(bcq_rows(authors, real, imagined), lambda dtype: bcq_rows(authors, real, imagined, dtype)),
    ]
    wall = time.perf_counter() - start
    failed = sum(r.verdict == "FAIL" for r in rows)
    header = (
        f"authors' commit {authors.commit}; torch {torch.__version__}, {torch.get_num_threads()} threads; "
        f"{len(rows)} rows, {failed} FAIL; {wall:.0f} s"
    )
    table = markdown(rows)
    print(header + "\n\n" + table)
    if opts.out:
        if opts.out.suffix == ".json":
            payload = {
                "authors_commit": authors.commit,
                "wall_s": wall,
                "rows": [{**asdict(r), "verdict": r.verdict} for r in rows],
            }
            opts.out.write_text(json.dumps(payload, indent=1))
        else:
            opts.out.write_text(f"{header}\n\n{table}\n")


if __name__ == "__main__":
    main()
