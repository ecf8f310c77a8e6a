"""What every base learner shares: the batch type, the learner interface, small network helpers,
and the loss pieces both forms of a learner (one seed, a stack of seeds) compute with.

A learner is updated on a :class:`Batch` of torch tensors and acts on numpy observations. Data-
dependent preprocessing (state normalisation, reward scaling) is fitted once on the *real* data
by :meth:`Learner.prepare` and then applied inside ``update`` and ``act`` to every batch, real and
imagined rows alike, so imagined samples always get exactly the treatment real ones get.

Everything a learner needs to continue bit-for-bit (networks, target networks, optimisers,
schedules, its update counter, the preprocessing constants) is in ``state_dict()``: plain dicts
of tensors and Python numbers that ``torch.load(weights_only=True)`` accepts. A learner is built
on the CPU (so a seed's initial weights are the same everywhere) and moved with :meth:`Learner.to`;
its state is always given in host memory, so a state saved on one device loads on any other.

Each learner's losses are written once, as functions of tensors and a :class:`Reduction`: a single
learner's batch is (B, ·) and its losses are scalars; a stack's is (S, B, ·) and its losses are
one per seed, (S,). The single form reduces with exactly the operations it always used
(``Tensor.mean``, ``F.mse_loss``), so a single learner's numbers are those of its own update; a
stack with one seed computes the same numbers too (bitwise on CPU in fp32, 1 and 2 threads), but
it is not faster for every learner (IQL's one-seed stack measured about 9 % slower on one thread,
small BCQ networks slower still), so the single form keeps its plain networks.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from cabi_core.hardware import autocast
from cabi_core.transitions import Transitions


@dataclass(frozen=True)
class Batch:
    """A mini-batch as float32 tensors; ``rewards`` and ``terminals`` are 1-D of length B."""

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_observations: torch.Tensor
    terminals: torch.Tensor

    def __len__(self) -> int:
        return self.observations.shape[0]

    def to(self, device: torch.device) -> Batch:
        return Batch(*(t.to(device) for t in vars(self).values()))

    @staticmethod
    def from_transitions(t: Transitions) -> Batch:
        return Batch(
            torch.as_tensor(t.observations),
            torch.as_tensor(t.actions),
            torch.as_tensor(t.rewards),
            torch.as_tensor(t.next_observations),
            torch.as_tensor(t.terminals),
        )


class LearnerConfig(BaseModel):
    """Settings every learner has. Subclasses add their own; unknown keys are an error."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    discount: float = 0.99
    tau: float = 0.005
    max_action: float = 1.0
    # State normalisation with the real data's mean/std (TD3_BC's recipe): applied to real and
    # imagined observations in update() and to the environment's observations in act().
    normalize_states: bool = False
    state_std_eps: float = 1e-3
    # 0: the population std (numpy's default, as TD3_BC's own code); 1: the sample std (torch.std,
    # as the authors' CABI release computes it)
    state_std_ddof: int = Field(0, ge=0, le=1)
    # "return_range": r ← r · 1000 / (max − min episode return of the dataset) (IQL on MuJoCo).
    reward_scaling: Literal["none", "return_range"] = "none"


def mlp(
    in_dim: int,
    out_dim: int,
    hidden: Sequence[int],
    *,
    dropout: float = 0.0,
) -> nn.Sequential:
    """Linear → ReLU (→ Dropout) for each hidden width, then a linear output layer."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def mlp_forward(net: nn.Sequential, x: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """``net(x)``; with ``bf16`` the hidden layers run under bfloat16 autocast on ``x``'s device
    (AMX on a CPU) and the output layer in float32 on the up-cast activations. Meant for no-grad
    target computations."""
    if not bf16:
        return net(x)
    with autocast(x.device):
        h = x
        for layer in list(net)[:-1]:
            h = layer(h)
    return net[-1](h.float())


def step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One step of ``optimizer`` on the gradient of ``loss`` with respect to its own parameters
    only. The networks a loss runs through on its way (the critic under an actor's loss) get no
    gradient, which they would only throw away, so no ``zero_grad`` is needed before a step."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for p, g in zip(params, torch.autograd.grad(loss, params), strict=True):
        p.grad = g
    optimizer.step()


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging: θ_target ← (1 − τ) θ_target + τ θ."""
    for tp, sp in zip(target.parameters(), source.parameters(), strict=False):
        tp.lerp_(sp, tau)


class Reduction:
    """How a loss averages over the batch: all of it (one learner, a scalar) or per seed (a stack
    whose first dimension is the seed, one value per seed)."""

    def __init__(self, per_seed: bool) -> None:
        self.per_seed = per_seed

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean(tuple(range(1, x.ndim))) if self.per_seed else x.mean()

    def mse(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.mean((x - y).pow(2)) if self.per_seed else F.mse_loss(x, y)

    def total(self, loss: torch.Tensor) -> torch.Tensor:
        """The scalar to differentiate: the seeds share no parameters, so the sum of their losses
        gives each seed exactly its own loss's gradient."""
        return loss.sum() if self.per_seed else loss


ONE_SEED, PER_SEED = Reduction(per_seed=False), Reduction(per_seed=True)


def bellman_target(
    rewards: torch.Tensor, terminals: torch.Tensor, discount: float, next_value: torch.Tensor
) -> torch.Tensor:
    """r + γ (1 − d) · next_value."""
    return rewards + discount * (1.0 - terminals) * next_value


def twin_critic_loss(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor, red: Reduction) -> torch.Tensor:
    """Both critics' squared error to one target."""
    return red.mse(q1, target) + red.mse(q2, target)


def return_range_scale(episode_returns: np.ndarray) -> float:
    """IQL's MuJoCo reward scale: 1000 / (max − min) of the dataset's episode returns."""
    returns = np.asarray(episode_returns, dtype=np.float64)
    if returns.size < 2:
        raise ValueError("reward scaling by return range needs at least two episode returns")
    spread = float(returns.max() - returns.min())
    if spread <= 0:
        raise ValueError("episode returns are all equal: the return-range scale is undefined")
    return 1000.0 / spread


def on_device(obj: Any) -> bool:
    """Whether ``obj`` (a tensor, or dicts and lists of them) holds a tensor outside host memory."""
    if isinstance(obj, torch.Tensor):
        return obj.device.type != "cpu"
    if isinstance(obj, dict):
        return any(on_device(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(on_device(v) for v in obj)
    return False


def to_host(obj: Any) -> Any:
    """``obj`` with every tensor in host memory; ``obj`` itself when it holds none elsewhere, so
    a CPU learner's state is the very object it always was (``torch.save`` writes the same bytes)."""
    if not on_device(obj):
        return obj
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        out = copy.copy(obj)  # keeps an OrderedDict's type and a state dict's _metadata
        for k, v in obj.items():
            out[k] = to_host(v)
        return out
    return type(obj)(to_host(v) for v in obj)


def learner_state(
    name: str,
    config: LearnerConfig,
    total_updates: int,
    obs_mean: torch.Tensor,
    obs_std: torch.Tensor,
    reward_scale: float,
    modules: dict[str, Any],
    optimizers: dict[str, Any],
) -> dict[str, Any]:
    """The one format of a learner's state (a single learner's, or one seed's of a stack):
    everything :meth:`Learner.load_state_dict` needs to continue exactly, in host memory."""
    return {
        "name": name,
        "config": config.model_dump(mode="json"),
        "total_updates": total_updates,
        "obs_mean": obs_mean.clone().cpu(),
        "obs_std": obs_std.clone().cpu(),
        "reward_scale": float(reward_scale),
        "modules": to_host(modules),
        "optimizers": to_host(optimizers),
    }


class Learner(ABC):
    """The interface the training loop sees. Subclasses set ``name`` and build their networks."""

    name: ClassVar[str]
    config: LearnerConfig

    def __init__(self, obs_dim: int, act_dim: int, config: LearnerConfig) -> None:
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.config = config
        self.total_updates = 0
        self.obs_mean = torch.zeros(obs_dim)
        self.obs_std = torch.ones(obs_dim)
        self.reward_scale = 1.0
        self.device = torch.device("cpu")

    def to(self, device: torch.device) -> Learner:
        """Move the networks, the optimisers' state and the preprocessing constants to ``device``
        (in place; returns the learner). Environments stay on the CPU: :meth:`act` takes and
        gives numpy arrays."""
        if device == self.device:
            return self
        self.device = device
        before = [p for m in self.modules().values() for p in m.parameters()]
        for m in self.modules().values():
            m.to(device)
        # CPU -> CUDA changes each parameter in place; a move torch cannot do in place (to the
        # meta device, say) gives new parameters, which the optimisers are pointed at here
        after = [p for m in self.modules().values() for p in m.parameters()]
        moved = {id(old): new for old, new in zip(before, after, strict=True)}
        for o in self.optimizers().values():
            if isinstance(o, torch.optim.Optimizer):
                state = o.state_dict()
                for group in o.param_groups:
                    group["params"] = [moved.get(id(p), p) for p in group["params"]]
                o.load_state_dict(state)  # casts any state onto the parameters' device
        self.obs_mean, self.obs_std = self.obs_mean.to(device), self.obs_std.to(device)
        return self

    # -- preprocessing, fitted on the real data only ------------------------------------------
    def prepare(self, real: Transitions, episode_returns: np.ndarray | None = None) -> None:
        """Fit the state statistics and reward scale on the real dataset (call once, before training)."""
        if self.config.normalize_states:
            obs = real.observations.astype(np.float64)
            self.obs_mean = torch.as_tensor(obs.mean(0), dtype=torch.float32, device=self.device)
            self.obs_std = torch.as_tensor(
                obs.std(0, ddof=self.config.state_std_ddof) + self.config.state_std_eps,
                dtype=torch.float32,
                device=self.device,
            )
        if self.config.reward_scaling == "return_range":
            if episode_returns is None:
                raise ValueError(f"{self.name}: reward_scaling='return_range' needs episode_returns")
            self.reward_scale = return_range_scale(episode_returns)

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.config.normalize_states:
            return obs
        return (obs - self.obs_mean) / self.obs_std

    def preprocess(self, batch: Batch) -> Batch:
        """The batch as the networks see it: normalised states, scaled rewards."""
        rewards = batch.rewards * self.reward_scale if self.reward_scale != 1.0 else batch.rewards
        return Batch(
            self.normalize(batch.observations),
            batch.actions,
            rewards,
            self.normalize(batch.next_observations),
            batch.terminals,
        )

    # -- the learner proper --------------------------------------------------------------------
    @abstractmethod
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient step on a raw batch; returns detached 0-dim tensors (call float() to log)."""

    @abstractmethod
    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic actions for already-normalised observations (B, obs_dim)."""

    @torch.no_grad()
    def act(self, observations: np.ndarray) -> np.ndarray:
        """Evaluation policy on raw environment observations, (obs_dim,) or (B, obs_dim)."""
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32)).to(self.device)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        self.train_mode(False)
        try:
            actions = self._act(self.normalize(obs))
        finally:
            self.train_mode(True)
        out = actions.clamp(-self.config.max_action, self.config.max_action).cpu().numpy()
        return out[0] if single else out

    def modules(self) -> dict[str, nn.Module]:
        """Named networks (including targets), for checkpointing and train/eval mode switches."""
        return {k: v for k, v in vars(self).items() if isinstance(v, nn.Module)}

    def optimizers(self) -> dict[str, Any]:
        """Named optimisers and lr schedulers (anything with state_dict/load_state_dict)."""
        return {
            k: v
            for k, v in vars(self).items()
            if isinstance(v, (torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler))
        }

    def train_mode(self, flag: bool) -> None:
        for m in self.modules().values():
            m.train(flag)

    def state_dict(self) -> dict[str, Any]:
        return learner_state(
            self.name,
            self.config,
            self.total_updates,
            self.obs_mean,
            self.obs_std,
            self.reward_scale,
            {k: m.state_dict() for k, m in self.modules().items()},
            {k: o.state_dict() for k, o in self.optimizers().items()},
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["name"] != self.name:
            raise ValueError(f"checkpoint is for learner {state['name']!r}, not {self.name!r}")
        if state["config"] != self.config.model_dump(mode="json"):
            raise ValueError(
                f"{self.name}: checkpoint config differs from this learner's config:\n"
                f"  checkpoint: {state['config']}\n  this:       {self.config.model_dump(mode='json')}"
            )
        self.total_updates = int(state["total_updates"])
        self.obs_mean = state["obs_mean"].clone().to(self.device)
        self.obs_std = state["obs_std"].clone().to(self.device)
        self.reward_scale = float(state["reward_scale"])
        for k, m in self.modules().items():
            m.load_state_dict(state["modules"][k])
        for k, o in self.optimizers().items():
            o.load_state_dict(state["optimizers"][k])
