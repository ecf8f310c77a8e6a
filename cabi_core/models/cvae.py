"""CVAE rollout policies: forward pi_f(a | s) and backward pi_b(a | s').

Both are the same conditional VAE, conditioned on a different state (s for forward rollouts,
s' for backward ones). Sampling draws z ~ N(0, I) clipped to [-0.5, 0.5] ("stochastic
inference" in the authors' code), which keeps sampled actions near the data's modes.

Training length (``schedule``):

- ``authors`` (the default): as the authors' code, ``max_steps`` = 200 gradient steps on batches
  drawn from all rows, no hold-out, the final weights kept.
- ``held_out``: up to ``max_steps`` = 20,000 steps on 90 % of the rows, the held-out loss
  evaluated every ``eval_every`` steps, the best snapshot kept, stopping after ``patience``
  evaluations without a relative improvement of ``min_rel_improvement``.
  ``benchmarks/cvae_length.py`` measured 200 steps to be far from converged (door-human held-out
  reconstruction MSE 0.0189 at 200 steps, 0.0095 at the 5k-10k plateau).
"""

from __future__ import annotations

import copy
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, cast

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from cabi_core.hardware import host_randn
from cabi_core.transitions import Transitions

Direction = Literal["forward", "backward"]


class CVAEConfig(BaseModel):
    """Rollout-policy settings; architecture and loss as the authors' code."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    hidden_units: int = Field(750, ge=1)
    hidden_layers: int = Field(2, ge=1)
    latent_factor: int = Field(2, ge=1, description="latent dim = latent_factor x action dim")
    kl_weight: float = Field(0.5, ge=0)
    lr: float = Field(1e-3, gt=0)
    batch_size: int = Field(256, ge=1)
    schedule: Literal["authors", "held_out"] = Field(
        "authors",
        description="authors: max_steps (200) steps on all rows, final weights (the authors' code); "
        "held_out: up to max_steps (20k) steps, the best snapshot on a hold-out, early stopping",
    )
    max_steps: int = Field(200, ge=1, description="gradient steps (held_out: the upper bound)")
    eval_every: int = Field(500, ge=1)
    patience: int | None = Field(6, ge=1, description="evaluations without improvement before stopping")
    min_rel_improvement: float = Field(
        0.005, ge=0, description="a held-out loss must beat the best by this fraction to reset patience"
    )
    holdout_fraction: float = Field(0.1, gt=0, lt=1)
    holdout_max: int = Field(5000, ge=1)
    latent_clip: float = Field(0.5, gt=0, description="|z| bound at sampling")
    log_std_min: float = -4.0
    log_std_max: float = 15.0

    @model_validator(mode="before")
    @classmethod
    def _schedule_default_steps(cls, values: dict) -> dict:
        """``max_steps`` defaults to the schedule's own length: 200 (authors), 20,000 (held_out)."""
        if isinstance(values, dict) and values.get("max_steps") is None:
            values = {**values, "max_steps": SCHEDULE_STEPS[values.get("schedule", "authors")]}
        return values


SCHEDULE_STEPS = {"authors": 200, "held_out": 20_000}


def _mlp(in_dim: int, out_dim: int, hidden: int, layers: int) -> nn.Sequential:
    dims = [in_dim] + [hidden] * layers
    mods: list[nn.Module] = []
    for a, b in itertools.pairwise(dims):
        mods += [nn.Linear(a, b), nn.ReLU()]
    mods.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*mods)


class ConditionalVAE(nn.Module):
    """Encoder E(c, a) -> N(mu, sigma) over z; decoder D(c, z) -> max_action * tanh(.)."""

    max_action: torch.Tensor  # a registered buffer

    def __init__(self, cond_dim: int, act_dim: int, max_action: np.ndarray, config: CVAEConfig):
        super().__init__()
        self.latent_dim = config.latent_factor * act_dim
        self.encoder = _mlp(cond_dim + act_dim, 2 * self.latent_dim, config.hidden_units, config.hidden_layers)
        self.decoder = _mlp(cond_dim + self.latent_dim, act_dim, config.hidden_units, config.hidden_layers)
        self.register_buffer("max_action", torch.as_tensor(max_action, dtype=torch.float32))
        self.log_std_bounds = (config.log_std_min, config.log_std_max)
        self.latent_clip = config.latent_clip

    def encode(self, cond: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.encoder(torch.cat([cond, actions], -1)).chunk(2, -1)
        return mean, log_std.clamp(*self.log_std_bounds)

    def decode(self, cond: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.decoder(torch.cat([cond, z], -1)))

    def loss(self, cond: torch.Tensor, actions: torch.Tensor, kl_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(total loss, reconstruction MSE) with the reparameterised latent."""
        mean, log_std = self.encode(cond, actions)
        std = log_std.exp()
        z = mean + std * host_randn(std)
        recon = ((self.decode(cond, z) - actions) ** 2).mean()
        kl = -0.5 * (1 + 2 * log_std - mean**2 - std**2).mean()
        return recon + kl_weight * kl, recon

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions for ``cond``; the latents come from the (CPU) ``generator`` on every device."""
        z = torch.randn(len(cond), self.latent_dim, generator=generator).to(cond.device)
        return self.decode(cond, z.clamp(-self.latent_clip, self.latent_clip))


@dataclass
class RolloutPolicy:
    """A fitted CVAE and which state it conditions on."""

    direction: Direction
    config: CVAEConfig
    network: ConditionalVAE

    @torch.no_grad()
    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.network.sample(states, generator)

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        arrays = {k: v.detach().cpu().numpy().copy() for k, v in self.network.state_dict().items()}
        cond_dim = cast(nn.Linear, self.network.encoder[0]).in_features - self.network.max_action.numel()
        meta = {
            "direction": self.direction,
            "config": self.config.model_dump(mode="json"),
            "cond_dim": cond_dim,
            "act_dim": self.network.max_action.numel(),
        }
        return arrays, meta

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray], meta: dict, device: torch.device | None = None) -> RolloutPolicy:
        """The policy stored by :meth:`to_arrays`, its weights on ``device`` (default the CPU)."""
        config = CVAEConfig(**meta["config"])
        net = ConditionalVAE(int(meta["cond_dim"]), int(meta["act_dim"]), arrays["max_action"], config)
        net.load_state_dict({k: torch.as_tensor(v) for k, v in arrays.items()})
        return RolloutPolicy(meta["direction"], config, net.to(device or torch.device("cpu")).eval())


@dataclass
class CVAEFitReport:
    steps_run: int
    best_step: int
    eval_steps: list[int]
    holdout_loss: list[float]
    holdout_recon: list[float]
    best_holdout_loss: float
    seconds: float
    loss_on: str = "holdout"  # "train" under the authors' schedule, which holds nothing out

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _pairs(data: Transitions, direction: Direction) -> tuple[torch.Tensor, torch.Tensor]:
    cond = data.observations if direction == "forward" else data.next_observations
    return torch.as_tensor(cond), torch.as_tensor(data.actions)


def fit_rollout_policy(
    data: Transitions,
    direction: Direction,
    max_action: np.ndarray | float,
    config: CVAEConfig | None = None,
    seed: int = 0,
    progress: Callable[[int, float], None] | None = None,
    device: torch.device | None = None,
) -> tuple[RolloutPolicy, CVAEFitReport]:
    """Fit pi_f(a | s) (forward) or pi_b(a | s') (backward) on the ``config.schedule``.
    ``device`` (default the CPU) holds the data and the network; the split, the initial weights
    and the batches' rows are drawn on the CPU, the same on every device."""
    config = config or CVAEConfig()
    device = device or torch.device("cpu")
    if len(data) < 2:
        raise ValueError(f"need at least 2 transitions to fit a CVAE, got {len(data)}")
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    cond, act = (t.to(device) for t in _pairs(data, direction))
    max_action = np.broadcast_to(np.asarray(max_action, np.float32), (data.act_dim,)).copy()
    net = ConditionalVAE(data.obs_dim, data.act_dim, max_action, config).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    if config.schedule == "authors":
        return _fit_fixed(net, opt, cond, act, config, gen, direction, progress)
    n_hold = min(int(len(data) * config.holdout_fraction) + 1, config.holdout_max, len(data) - 1)
    perm = torch.randperm(len(data), generator=gen).to(device)
    c_hold, a_hold = cond[perm[:n_hold]], act[perm[:n_hold]]
    c_train, a_train = cond[perm[n_hold:]], act[perm[n_hold:]]

    best_loss, best_step, best_state = math.inf, 0, copy.deepcopy(net.state_dict())
    evals, losses, recons = [], [], []
    stale, step = 0, 0
    start = time.perf_counter()
    while step < config.max_steps:
        idx = torch.randint(len(c_train), (config.batch_size,), generator=gen).to(device)
        loss, _ = net.loss(c_train[idx], a_train[idx], config.kl_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % config.eval_every == 0 or step == config.max_steps:
            h_loss, h_recon = _holdout(net, c_hold, a_hold, config, seed)
            evals.append(step)
            losses.append(h_loss)
            recons.append(h_recon)
            if progress is not None:
                progress(step, h_loss)
            stale = 0 if h_loss < best_loss * (1 - config.min_rel_improvement) else stale + 1
            if h_loss < best_loss:
                best_loss, best_step = h_loss, step
                best_state = copy.deepcopy(net.state_dict())
            if config.patience is not None and stale >= config.patience:
                break
    net.load_state_dict(best_state)
    report = CVAEFitReport(step, best_step, evals, losses, recons, best_loss, time.perf_counter() - start)
    return RolloutPolicy(direction, config, net.eval()), report


def _fit_fixed(
    net: ConditionalVAE,
    opt: torch.optim.Optimizer,
    cond: torch.Tensor,
    act: torch.Tensor,
    config: CVAEConfig,
    gen: torch.Generator,
    direction: Direction,
    progress: Callable[[int, float], None] | None,
) -> tuple[RolloutPolicy, CVAEFitReport]:
    """The authors' schedule: ``max_steps`` steps on batches drawn from every row, the final
    weights kept. With no hold-out, the report's losses are the training batches' (the mean of
    each ``eval_every`` steps), and its best step is the last."""
    start = time.perf_counter()
    evals, losses, recons = [], [], []
    window_loss, window_recon, window = 0.0, 0.0, 0
    for step in range(1, config.max_steps + 1):
        idx = torch.randint(len(cond), (config.batch_size,), generator=gen).to(cond.device)
        loss, recon = net.loss(cond[idx], act[idx], config.kl_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        window_loss, window_recon, window = (
            window_loss + float(loss.detach()),
            window_recon + float(recon.detach()),
            window + 1,
        )
        if step % config.eval_every == 0 or step == config.max_steps:
            evals.append(step)
            losses.append(window_loss / window)
            recons.append(window_recon / window)
            window_loss, window_recon, window = 0.0, 0.0, 0
            if progress is not None:
                progress(step, losses[-1])
    seconds = time.perf_counter() - start
    report = CVAEFitReport(config.max_steps, config.max_steps, evals, losses, recons, losses[-1], seconds, "train")
    return RolloutPolicy(direction, config, net.eval()), report


@torch.no_grad()
def _holdout(
    net: ConditionalVAE, cond: torch.Tensor, act: torch.Tensor, config: CVAEConfig, seed: int
) -> tuple[float, float]:
    """Held-out ELBO loss and reconstruction MSE, with a fixed latent draw so evals compare (the
    training RNG of the CPU, and of the GPU when the data is there, is left as it was)."""
    devices = [cond.device.index or 0] if cond.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices, device_type="cuda"):
        torch.manual_seed(seed + 1)
        loss, recon = net.loss(cond, act, config.kl_weight)
    return float(loss), float(recon)
