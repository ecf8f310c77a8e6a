"""Probabilistic dynamics ensembles, forward p(s', r | s, a) and backward p(s, r | s', a).

One ``GaussianEnsemble`` holds every member's weights in stacked tensors, so a training step of
all members is one batched matmul per layer (each member sees its own bootstrap batch). A
``DynamicsModel`` wraps it with the direction's meaning:

- forward:  input (s, a),  output s' = s + delta and r
- backward: input (s', a), output s  = s' + delta and r(s, a)

Both directions therefore share one code path: an *anchor* state and an action go in, the
*other* state and the reward come out. Inference picks one elite per sample and runs each
member only on its own samples, so no member computes outputs that are thrown away.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, cast

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from cabi_core.hardware import autocast, choose_precision
from cabi_core.models.fit_state import FitCheckpoint, FitState
from cabi_core.transitions import Transitions

Direction = Literal["forward", "backward"]


class DynamicsConfig(BaseModel):
    """Ensemble settings; defaults are CABI's (the paper's appendix, and the authors' code where it is silent)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    ensemble_size: int = Field(7, ge=1)
    num_elites: int = Field(5, ge=1)
    hidden_layers: int = Field(4, ge=1)
    hidden_units: int = Field(400, ge=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(7.5e-5, ge=0, description="Adam's coupled L2 (see loss_form for what it covers)")
    loss_form: Literal["authors", "summed"] = Field(
        "authors",
        description="authors: the Gaussian NLL averaged over members, rows and output dimensions, "
        "L2 on every parameter (the authors' code); summed: the NLL summed over members and "
        "dimensions, averaged over rows, L2 on the weight matrices only, so the L2 and log-std "
        "bound terms weigh E*D times less against the data term",
    )
    lr_decay: float = Field(0.99, gt=0, le=1, description="lr multiplied by this after every epoch")
    batch_size: int = Field(256, ge=1)
    epochs: int = Field(100, ge=1, description="appendix A and code: 100 (code uses 80 on Adroit)")
    early_stop_patience: int | None = Field(
        None, ge=1, description="code option: stop after this many epochs with no member improving"
    )
    holdout_fraction: float = Field(0.2, gt=0, lt=1)
    holdout_max: int = Field(1000, ge=1)
    max_logstd_init: float = 1.0
    min_logstd_init: float = -5.0
    logstd_bound_penalty: float = Field(0.01, ge=0)
    bootstrap: bool = Field(True, description="each member trains on its own bootstrap resample")
    normalize_inputs: bool = Field(
        False, description="standardise inputs with training statistics (the authors' code does not)"
    )
    fused_adam: bool = Field(
        True,
        description="Adam as one fused kernel over each parameter (the same update up to float "
        "rounding; 1.2-1.45x a training step at the paper's size, the optimiser being memory-bound); "
        "its accuracy guard passed, see the note at training_precision",
    )
    precision: Literal["fp32", "bf16", "auto"] = Field(
        "auto",
        description="training matmuls: bf16 autocast, fp32, or auto (bf16 for ensembles at least "
        "BF16_MIN_WIDTH wide where the CPU has bf16 units; its accuracy guard passed, see training_precision)",
    )

    @model_validator(mode="after")
    def _elites_fit(self) -> DynamicsConfig:
        if self.num_elites > self.ensemble_size:
            raise ValueError(f"num_elites ({self.num_elites}) cannot exceed ensemble_size ({self.ensemble_size})")
        return self


def holdout_size(n: int, config: DynamicsConfig) -> int:
    """min(20 % of N + 1, 1000), as the authors' code splits its data."""
    return min(int(n * config.holdout_fraction) + 1, config.holdout_max, n - 1)


class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: (E, B, in) -> (E, B, out)."""

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_features))
        # Truncated-normal init with std 1/(2 sqrt(in)), as MBPO-family ensembles use.
        nn.init.trunc_normal_(self.weight, std=1.0 / (2.0 * math.sqrt(in_features)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)

    def forward_member(self, x: torch.Tensor, member: int) -> torch.Tensor:
        """One member on a plain (B, in) batch."""
        return torch.addmm(self.bias[member, 0], x, self.weight[member])


class GaussianEnsemble(nn.Module):
    """E MLPs (Swish) with a diagonal Gaussian head and learnable soft log-std bounds."""

    input_mean: torch.Tensor  # registered buffers
    input_std: torch.Tensor

    def __init__(self, in_dim: int, out_dim: int, config: DynamicsConfig) -> None:
        super().__init__()
        e, h = config.ensemble_size, config.hidden_units
        dims = [in_dim] + [h] * config.hidden_layers
        self.hidden = nn.ModuleList(EnsembleLinear(e, a, b) for a, b in itertools.pairwise(dims))
        self.head = EnsembleLinear(e, h, 2 * out_dim)
        self.max_logstd = nn.Parameter(torch.full((out_dim,), config.max_logstd_init))
        self.min_logstd = nn.Parameter(torch.full((out_dim,), config.min_logstd_init))
        self.register_buffer("input_mean", torch.zeros(in_dim))
        self.register_buffer("input_std", torch.ones(in_dim))
        self.out_dim = out_dim

    def _bound(self, raw_logstd: torch.Tensor) -> torch.Tensor:
        # Soft clamp into [min, max] with softplus, so gradients never vanish at the bounds.
        logstd = self.max_logstd - nn.functional.softplus(self.max_logstd - raw_logstd)
        return self.min_logstd + nn.functional.softplus(logstd - self.min_logstd)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """All members: x (E, B, in) -> mean, logstd (E, B, out)."""
        h = (x - self.input_mean) / self.input_std
        for layer in self.hidden:
            h = nn.functional.silu(layer(h))
        mean, raw = self.head(h).chunk(2, dim=-1)
        return mean, self._bound(raw)

    def forward_member(self, x: torch.Tensor, member: int) -> tuple[torch.Tensor, torch.Tensor]:
        """One member: x (B, in) -> mean, logstd (B, out)."""
        h = (x - self.input_mean) / self.input_std
        for layer in self.hidden:
            h = nn.functional.silu(cast(EnsembleLinear, layer).forward_member(h, member))
        mean, raw = self.head.forward_member(h, member).chunk(2, dim=-1)
        return mean, self._bound(raw)

    def weight_parameters(self) -> list[nn.Parameter]:
        return [p for layer in [*self.hidden, self.head] for p in (layer.weight,)]

    def member_state(self, member: int) -> dict[str, torch.Tensor]:
        """A copy of one member's slice of every stacked tensor (for best-snapshot keeping)."""
        return {name: p[member].detach().clone() for name, p in self.named_parameters() if p.dim() == 3}

    def load_member_state(self, member: int, state: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            params = dict(self.named_parameters())
            for name, value in state.items():
                params[name][member].copy_(value)


def _nll_terms(mean: torch.Tensor, logstd: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The Gaussian NLL of each member, row and dimension, without the constant log sqrt(2 pi)."""
    return 0.5 * (mean - target) ** 2 * torch.exp(-2.0 * logstd) + logstd


def ensemble_loss(
    net: GaussianEnsemble, mean: torch.Tensor, logstd: torch.Tensor, target: torch.Tensor, config: DynamicsConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss to minimise, data term) of one training batch of shape (E, B, D).

    The authors' form is a mean over members, rows and dimensions; the summed form adds the
    members' per-row sums over dimensions. The log-std bound penalty is the same in both, so its
    weight against the data term, like the L2's, differs by E*D between them.
    """
    terms = _nll_terms(mean, logstd, target)
    nll = terms.mean() if config.loss_form == "authors" else terms.sum(-1).mean(-1).sum()
    bounds = config.logstd_bound_penalty * (net.max_logstd.mean() - net.min_logstd.mean())
    return nll + bounds, nll


@dataclass
class DynamicsModel:
    """A fitted ensemble with its direction and elites; all the imagination code needs."""

    direction: Direction
    obs_dim: int
    act_dim: int
    config: DynamicsConfig
    network: GaussianEnsemble
    elites: list[int]
    holdout_mse: list[float] = field(default_factory=list)

    @property
    def num_elites(self) -> int:
        return len(self.elites)

    @property
    def device(self) -> torch.device:
        return self.network.head.weight.device

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        """Weights as one array per tensor, and the attrs needed to rebuild the model."""
        arrays = {k: v.detach().cpu().numpy().copy() for k, v in self.network.state_dict().items()}
        meta = {
            "direction": self.direction,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "config": self.config.model_dump(mode="json"),
            "elites": self.elites,
            "holdout_mse": self.holdout_mse,
        }
        return arrays, meta

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray], meta: dict, device: torch.device | None = None) -> DynamicsModel:
        """The model stored by :meth:`to_arrays`, its weights on ``device`` (default the CPU)."""
        config = DynamicsConfig(**meta["config"])
        obs_dim, act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
        net = GaussianEnsemble(obs_dim + act_dim, obs_dim + 1, config)
        net.load_state_dict({k: torch.as_tensor(v) for k, v in arrays.items()})
        net.to(device or torch.device("cpu"))
        return DynamicsModel(
            meta["direction"],
            obs_dim,
            act_dim,
            config,
            net.eval(),
            [int(e) for e in meta["elites"]],
            list(meta.get("holdout_mse", [])),
        )

    def _inputs(self, anchor: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.cat([anchor, actions], dim=-1)

    @torch.no_grad()
    def sample(
        self,
        anchor: torch.Tensor,
        actions: torch.Tensor,
        elite_pos: torch.Tensor,
        generator: torch.Generator | None = None,
        deterministic: bool = False,
        elite_outputs: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One Gaussian sample per row from the elite at position ``elite_pos[row]``.

        Returns (other_state, reward): s' for a forward model, s for a backward one.
        Each elite is evaluated only on the rows assigned to it, unless ``elite_outputs`` (from
        :meth:`elite_outputs` on the same rows) already holds every elite's prediction. The noise
        is drawn from the (CPU) ``generator``, elite position by position, and moved to the
        model's device, so a seed draws the same noise on every device.
        """
        x = self._inputs(anchor, actions)
        out = torch.empty(len(x), self.obs_dim + 1, dtype=x.dtype, device=x.device)
        for pos, member in enumerate(self.elites):
            rows = (elite_pos == pos).nonzero(as_tuple=True)[0]
            if len(rows) == 0:
                continue
            if elite_outputs is None:
                mean, logstd = self.network.forward_member(x[rows], member)
            else:
                mean, logstd = elite_outputs[0][pos, rows], elite_outputs[1][pos, rows]
            if not deterministic:
                noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype).to(mean.device)
                mean = mean + noise * logstd.exp()
            out[rows] = mean
        return anchor + out[:, :-1], out[:, -1]

    @torch.no_grad()
    def elite_outputs(self, anchor: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every elite's (mean, log-std) of [other - anchor, reward] on every row, elites in
        position order: two (num_elites, B, obs + 1) tensors."""
        x = self._inputs(anchor, actions)
        means, logstds = zip(*(self.network.forward_member(x, m) for m in self.elites), strict=True)
        return torch.stack(means), torch.stack(logstds)

    @torch.no_grad()
    def holdout_errors(self, data: Transitions) -> np.ndarray:
        """MSE of each member's mean on ``data`` (targets as in training): shape (E,)."""
        x, y = (t.to(self.device) for t in make_training_pairs(data, self.direction))
        e = self.config.ensemble_size
        mean, _ = self.network(x.unsqueeze(0).expand(e, -1, -1))
        return ((mean - y) ** 2).mean(dim=(1, 2)).cpu().numpy()


def split_holdout(data: Transitions, config: DynamicsConfig, seed: int) -> tuple[Transitions, Transitions]:
    """(train, hold-out): a seeded random split with ``holdout_size`` rows held out."""
    perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed)).numpy()
    n_hold = holdout_size(len(data), config)
    return data.take(perm[n_hold:]), data.take(perm[:n_hold])


def rank_elites(holdout_mse: list[float] | np.ndarray, num_elites: int) -> list[int]:
    """The ``num_elites`` members with the lowest hold-out MSE, best first."""
    return [int(i) for i in np.argsort(np.asarray(holdout_mse), kind="stable")[:num_elites]]


def reselect_elites(model: DynamicsModel, holdout: Transitions) -> DynamicsModel:
    """The same ensemble with elites re-ranked on ``holdout`` (e.g. after members changed)."""
    errors = model.holdout_errors(holdout)
    return DynamicsModel(
        model.direction,
        model.obs_dim,
        model.act_dim,
        model.config,
        model.network,
        rank_elites(errors, model.config.num_elites),
        [float(e) for e in errors],
    )


def make_training_pairs(data: Transitions, direction: Direction) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs [anchor, a] and targets [other - anchor, r] for a direction."""
    obs = torch.as_tensor(data.observations)
    nxt = torch.as_tensor(data.next_observations)
    act = torch.as_tensor(data.actions)
    rew = torch.as_tensor(data.rewards).unsqueeze(-1)
    anchor, other = (obs, nxt) if direction == "forward" else (nxt, obs)
    return torch.cat([anchor, act], -1), torch.cat([other - anchor, rew], -1)


# ``auto`` may train wide ensembles in bf16 because it keeps the hold-out MSE within 2 % of fp32 at
# the paper's size (benchmarks/ensemble_throughput.py measures it): +0.3 % on the teacher system
# after 400 steps, -0.7 % on a rebuilt hopper-medium (20k rows, 20 epochs, forward); with the fused
# Adam as well (fused_adam): +0.1 % / +0.3 % (teacher, 1 / 2 threads) and +0.9 % (hopper-medium),
# at 2.06x the plain fp32 fit's samples/s there (1.45x for bf16 alone). Narrower ensembles gain
# nothing from bf16 (their matmuls are too small), so auto keeps them in fp32.
BF16_MIN_WIDTH = 256


def training_precision(config: DynamicsConfig, device: torch.device | None = None) -> str:
    """The precision ``fit_dynamics`` trains in on this CPU, or on ``device`` (recorded in its report)."""
    guard = config.hidden_units >= BF16_MIN_WIDTH
    return choose_precision(config.precision, guard_passed=guard, device=device)


@dataclass
class FitReport:
    """What happened during fitting: per-epoch curves, the snapshots kept, the speed."""

    epochs_run: int
    train_loss: list[float]
    holdout_mse: list[list[float]]  # per epoch, per member
    best_holdout_mse: list[float]  # per member, of the kept snapshot
    best_epoch: list[int]
    elites: list[int]
    train_samples: int
    holdout_samples: int
    seconds: float
    samples_per_second: float
    precision: str = "fp32"  # what training ran in (config.precision resolved on this CPU)
    resumed_from: list[list[int]] = field(default_factory=list)  # [epoch, batch] of each resume from a checkpoint

    def to_dict(self) -> dict:
        return dict(self.__dict__)


ProgressFn = Callable[[int, float, float], None]  # (epoch, train loss, best elite holdout mse)


def fit_dynamics(
    data: Transitions,
    direction: Direction,
    config: DynamicsConfig | None = None,
    seed: int = 0,
    progress: ProgressFn | None = None,
    device: torch.device | None = None,
    checkpoint: FitCheckpoint | None = None,
) -> tuple[DynamicsModel, FitReport]:
    """Fit an ensemble on ``data`` in one direction; keep each member's best hold-out snapshot.

    The hold-out split (min(20 % + 1, 1000) transitions) is drawn with ``seed``; elites are the
    ``num_elites`` members with the lowest hold-out MSE of the mean at their kept snapshot.
    ``device`` (default the CPU) holds the data and the network; the initial weights and every
    batch's rows are drawn on the CPU, so a seed starts from the same weights on every device.
    With ``checkpoint`` the fit saves its state every ``checkpoint.every_s`` seconds and a rerun
    continues from it, to the same result (:mod:`cabi_core.models.fit_state`); the caller
    removes the file once the model is kept.
    """
    config = config or DynamicsConfig()
    device = device or torch.device("cpu")
    if len(data) < 2:
        raise ValueError(f"need at least 2 transitions to fit dynamics, got {len(data)}")
    train, hold = split_holdout(data, config, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    torch.manual_seed(seed)
    x_train, y_train = (t.to(device) for t in make_training_pairs(train, direction))
    x_hold, y_hold = (t.to(device) for t in make_training_pairs(hold, direction))

    net = GaussianEnsemble(x_train.shape[1], y_train.shape[1], config).to(device)
    if config.normalize_inputs:
        net.input_mean.copy_(x_train.mean(0))
        net.input_std.copy_(x_train.std(0).clamp_min(1e-6))
    optimiser = _make_optimiser(net, config)
    precision = training_precision(config, device)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=config.lr_decay)
    e, n = config.ensemble_size, len(x_train)
    restored = checkpoint.restore(net, optimiser, scheduler) if checkpoint is not None else None
    if restored is None:
        state = FitState([math.inf] * e, [-1] * e, [net.member_state(m) for m in range(e)])
    else:
        state, epoch_rng = restored
        gen.set_state(epoch_rng)
    start = time.perf_counter()

    def elapsed() -> float:
        return state.seconds + time.perf_counter() - start

    while state.epoch < config.epochs and not state.stopped:
        epoch_rng = gen.get_state()  # the epoch's order is drawn again from here on a resume
        for idx in itertools.islice(_epoch_batches(n, e, config, gen), state.batch, None):
            idx = idx.to(device)
            loss = _train_step(net, optimiser, x_train[idx], y_train[idx], config, precision)
            state.loss_sum += loss
            state.batch += 1
            state.samples += idx.numel()
            if checkpoint is not None and checkpoint.due():
                checkpoint.save(state, net, optimiser, scheduler, epoch_rng, elapsed())
        scheduler.step()
        _end_epoch(state, net, _member_mse(net, x_hold, y_hold), config)
        if progress is not None:
            progress(state.epoch - 1, state.train_curve[-1], float(np.mean(sorted(state.best)[: config.num_elites])))
        if checkpoint is not None and checkpoint.due():
            checkpoint.save(state, net, optimiser, scheduler, gen.get_state(), elapsed())
    seconds = elapsed()
    for m in range(e):
        net.load_member_state(m, state.snapshots[m])
    best = [float(b) for b in state.best]
    elites = rank_elites(best, config.num_elites)
    model = DynamicsModel(direction, data.obs_dim, data.act_dim, config, net.eval(), elites, best)
    report = FitReport(
        epochs_run=len(state.train_curve),
        train_loss=state.train_curve,
        holdout_mse=state.holdout_curve,
        best_holdout_mse=best,
        best_epoch=state.best_epoch,
        elites=elites,
        train_samples=len(train),
        holdout_samples=len(hold),
        seconds=seconds,
        samples_per_second=state.samples / max(seconds, 1e-9),
        precision=precision,
        resumed_from=state.resumed_from,
    )
    return model, report


def _end_epoch(state: FitState, net: GaussianEnsemble, mse: list[float], config: DynamicsConfig) -> None:
    """Keep each improved member's snapshot, record the curves, count epochs without progress."""
    improved = False
    for m, err in enumerate(mse):
        if err < state.best[m]:
            state.best[m], state.best_epoch[m], improved = err, state.epoch, True
            state.snapshots[m] = net.member_state(m)
    state.train_curve.append(state.loss_sum / max(state.batch, 1))
    state.holdout_curve.append(mse)
    state.stale = 0 if improved else state.stale + 1
    patience = config.early_stop_patience
    state.stopped = patience is not None and state.stale >= patience
    state.epoch, state.batch, state.loss_sum = state.epoch + 1, 0, 0.0


def _make_optimiser(net: GaussianEnsemble, config: DynamicsConfig) -> torch.optim.Optimizer:
    if config.loss_form == "authors":
        return torch.optim.Adam(
            net.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=config.fused_adam
        )
    decayed = {id(p) for p in net.weight_parameters()}
    return torch.optim.Adam(
        [
            {"params": net.weight_parameters(), "weight_decay": config.weight_decay},
            {"params": [p for p in net.parameters() if id(p) not in decayed], "weight_decay": 0.0},
        ],
        lr=config.lr,
        fused=config.fused_adam,
    )


def _epoch_batches(n: int, members: int, config: DynamicsConfig, gen: torch.Generator):
    """Per-member index batches (E, B): a fresh bootstrap resample (or permutation) per epoch."""
    if config.bootstrap:
        order = torch.randint(n, (members, n), generator=gen)
    else:
        order = torch.stack([torch.randperm(n, generator=gen) for _ in range(members)])
    for start in range(0, n, config.batch_size):
        yield order[:, start : start + config.batch_size]


def _train_step(
    net: GaussianEnsemble,
    optimiser: torch.optim.Optimizer,
    x: torch.Tensor,
    y: torch.Tensor,
    config: DynamicsConfig,
    precision: str = "fp32",
) -> float:
    with autocast(x.device, enabled=precision == "bf16"):
        mean, logstd = net(x)
    loss, _ = ensemble_loss(net, mean.float(), logstd.float(), y, config)
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()
    return float(loss.detach())


@torch.no_grad()
def _member_mse(net: GaussianEnsemble, x: torch.Tensor, y: torch.Tensor) -> list[float]:
    e = net.head.weight.shape[0]
    mean, _ = net(x.unsqueeze(0).expand(e, -1, -1))
    return ((mean - y) ** 2).mean(dim=(1, 2)).tolist()
