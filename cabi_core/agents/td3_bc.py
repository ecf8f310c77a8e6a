"""TD3+BC (Fujimoto & Gu, 2021): TD3 with a behaviour-cloning term in the actor loss.

    critic:  Q_i(s, a) → r + γ (1 − d) min_j Q'_j(s', clip(π'(s') + clip(ε, ±c), ±max_a)),  ε ~ N(0, σ²)
    actor (every `policy_freq` critic steps):
             minimise  −λ · mean Q_1(s, π(s)) + mean (π(s) − a)²,   λ = α / mean |Q_1(s, π(s))|  (no grad)

States are normalised with the real data's mean/std (``normalize_states``); with CABI the BC
term covers the whole mixed batch, imagined rows included. Presets:

- ``cabi_code`` — the authors' CABI release, which produced the paper's CABI+TD3_BC numbers
                  (the default): its ``Net(layer_num=2)`` is an input block and two hidden blocks,
                  3 hidden layers × 256; the actor and the targets update on critic steps 1, 3,
                  5, … (its counter is read before it is incremented); states are normalised with
                  the sample std (``torch.std``) + 0.001.
- ``paper``     — the TD3+BC paper and its code: 2 hidden layers × 256, the actor on critic steps
                  2, 4, 6, …, the population std + 0.001.

:class:`TD3BCSeeds` is the same update for S seeds at once (one batched matmul per layer, see
``stacked.py``): each seed keeps its own networks, optimiser state, noise generator and sampler,
and reads and writes :class:`TD3BC`'s own state format, so the unit of checkpointing stays one
seed. Both forms run one update sequence (:class:`TD3BCUpdate`) over the same loss functions
(:func:`smoothed_target`, :func:`actor_loss`); in fp32 the stack computes what S separate :class:`TD3BC` runs compute, up
to float rounding.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from functools import partial
from typing import ClassVar, Literal

import torch
from torch import nn

from cabi_core.agents.base import (
    ONE_SEED,
    PER_SEED,
    Batch,
    Learner,
    LearnerConfig,
    Reduction,
    bellman_target,
    mlp,
    soft_update,
    step,
    twin_critic_loss,
)
from cabi_core.agents.spec import LearnerSpec
from cabi_core.agents.stacked import SeedStack, StackedMLP
from cabi_core.hardware import autocast, host_randn


class TD3BCConfig(LearnerConfig):
    alpha: float = 2.5
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_freq: int = 2
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    hidden_dim: int = 256
    n_hidden: int = 2
    normalize_states: bool = True
    # True: the actor and targets update on critic steps 1, 1 + policy_freq, … (the authors' CABI
    # release); False: on steps policy_freq, 2·policy_freq, … (TD3_BC's own code)
    actor_on_first_step: bool = False


PRESETS: dict[str, TD3BCConfig] = {
    "paper": TD3BCConfig(),
    "cabi_code": TD3BCConfig(n_hidden=3, actor_on_first_step=True, state_std_ddof=1),
}


def actor_step(updates_done: int, c: TD3BCConfig) -> bool:
    """Whether the critic step that brings the count to ``updates_done`` also updates the actor."""
    offset = 1 if c.actor_on_first_step else 0
    return (updates_done - offset) % c.policy_freq == 0


Policy = Callable[[torch.Tensor], torch.Tensor]
QFunction = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def smoothed_target(
    b: Batch,
    raw_noise: torch.Tensor,
    actor_target: Policy,
    critic1_target: QFunction,
    critic2_target: QFunction,
    c: TD3BCConfig,
) -> torch.Tensor:
    """The clipped double-Q target with target-policy smoothing (``raw_noise`` ~ N(0, 1))."""
    noise = (raw_noise * c.policy_noise).clamp(-c.noise_clip, c.noise_clip)
    next_act = (actor_target(b.next_observations) + noise).clamp(-c.max_action, c.max_action)
    target_q = torch.min(critic1_target(b.next_observations, next_act), critic2_target(b.next_observations, next_act))
    return bellman_target(b.rewards, b.terminals, c.discount, target_q)


def actor_loss(
    pi: torch.Tensor, q: torch.Tensor, actions: torch.Tensor, c: TD3BCConfig, red: Reduction
) -> tuple[torch.Tensor, torch.Tensor]:
    """(−λ · mean Q + BC, BC) with λ = α / mean |Q| (no gradient through λ)."""
    lmbda = c.alpha / red.mean(q.abs()).detach()
    bc_loss = red.mse(pi, actions)
    return -lmbda * red.mean(q) + bc_loss, bc_loss


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], max_action: float) -> None:
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden)
        self.max_action = max_action

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(obs))


class Critic(nn.Module):
    """Q(s, a) → (B,)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


class TD3BCUpdate:
    """The TD3_BC update sequence, written once over the reduction: :class:`TD3BC` runs it with
    ``ONE_SEED`` on its modules, :class:`TD3BCSeeds` with ``PER_SEED`` on its stacked networks.
    A form says only how its networks are called (``_pi``, ``_q``) and where its noise comes from."""

    config: TD3BCConfig
    total_updates: int
    actor: nn.Module
    actor_target: nn.Module
    critic1: nn.Module
    critic2: nn.Module
    critic1_target: nn.Module
    critic2_target: nn.Module
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer

    def _pi(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _update(self, b: Batch, raw_noise: torch.Tensor, red: Reduction) -> dict[str, torch.Tensor]:
        """One step on the preprocessed batch ``b``; ``raw_noise`` ~ N(0, 1) shaped like its actions."""
        c = self.config
        self.total_updates += 1

        # Critic: clipped double-Q target with target-policy smoothing.
        with torch.no_grad():
            target_q = smoothed_target(
                b,
                raw_noise,
                partial(self._pi, self.actor_target),
                partial(self._q, self.critic1_target),
                partial(self._q, self.critic2_target),
                c,
            )
        q1 = self._q(self.critic1, b.observations, b.actions)
        q2 = self._q(self.critic2, b.observations, b.actions)
        critic_loss = twin_critic_loss(q1, q2, target_q, red)
        step(self.critic_opt, red.total(critic_loss))
        metrics = {"critic_loss": critic_loss.detach(), "q1": red.mean(q1.detach())}

        # Actor and targets, every policy_freq critic updates.
        if actor_step(self.total_updates, c):
            pi = self._pi(self.actor, b.observations)
            loss, bc_loss = actor_loss(pi, self._q(self.critic1, b.observations, pi), b.actions, c, red)
            step(self.actor_opt, red.total(loss))
            for target, source in (
                (self.critic1_target, self.critic1),
                (self.critic2_target, self.critic2),
                (self.actor_target, self.actor),
            ):
                soft_update(target, source, c.tau)
            metrics.update(actor_loss=loss.detach(), bc_loss=bc_loss.detach())
        return metrics


class TD3BC(TD3BCUpdate, Learner):
    name: ClassVar[str] = "td3_bc"
    config: TD3BCConfig

    def __init__(self, obs_dim: int, act_dim: int, config: TD3BCConfig | None = None) -> None:
        super().__init__(obs_dim, act_dim, config or TD3BCConfig())
        c = self.config
        hidden = [c.hidden_dim] * c.n_hidden
        self.actor = Actor(obs_dim, act_dim, hidden, c.max_action)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic1 = Critic(obs_dim, act_dim, hidden)
        self.critic2 = Critic(obs_dim, act_dim, hidden)
        self.critic1_target = copy.deepcopy(self.critic1)
        self.critic2_target = copy.deepcopy(self.critic2)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.critic_opt = torch.optim.Adam([*self.critic1.parameters(), *self.critic2.parameters()], lr=c.critic_lr)

    def _pi(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        return net(obs)

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return net(obs, act)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        b = self.preprocess(batch)
        return self._update(b, host_randn(b.actions), ONE_SEED)

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)


Precision = Literal["fp32", "bf16"]


class TD3BCSeeds(TD3BCUpdate, SeedStack):
    """S TD3_BC seeds trained together (the contract is :class:`SeedStack`'s); each seed's
    Generator supplies the target-policy noise the single learner draws from the global RNG."""

    name: ClassVar[str] = "td3_bc"
    single: ClassVar[type] = TD3BC

    def __init__(
        self, learners: Sequence[TD3BC], generators: Sequence[torch.Generator], precision: Precision = "fp32"
    ) -> None:
        self._adopt(learners, generators, precision)
        c = self.config

        def stack(attr: str) -> StackedMLP:
            return StackedMLP.from_mlps([getattr(member, attr).net for member in learners])

        self.actor, self.actor_target = stack("actor"), stack("actor_target")
        self.critic1, self.critic2 = stack("critic1"), stack("critic2")
        self.critic1_target, self.critic2_target = stack("critic1_target"), stack("critic2_target")
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.critic_opt = torch.optim.Adam([*self.critic1.parameters(), *self.critic2.parameters()], lr=c.critic_lr)
        self._load_adams(learners, ("actor_opt", "critic_opt"))

    def _pi(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        with autocast(self.device, enabled=self.precision == "bf16"):
            out = net(obs)
        return self.config.max_action * torch.tanh(out.float())

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        with autocast(self.device, enabled=self.precision == "bf16"):
            out = net(torch.cat([obs, act], dim=-1))
        return out.float().squeeze(-1)

    def update(self, batches: Sequence[Batch]) -> dict[str, torch.Tensor]:
        """One TD3_BC step for every seed; metrics are per-seed tensors of shape (S,).

        Every loss is a per-seed mean over the batch, summed over seeds, so each seed's gradient is
        exactly its own loss's gradient (the seeds share no parameters).
        """
        b = self._stack(batches)
        shape = b.actions.shape[1:]
        raw_noise = torch.stack([torch.randn(shape, generator=g) for g in self.generators]).to(self.device)
        return self._update(b, raw_noise, PER_SEED)

    def _member_modules(self, i: int) -> dict:
        return {
            name: getattr(self, name).member_state(i, prefix="net.")
            for name in ("actor", "actor_target", "critic1", "critic2", "critic1_target", "critic2_target")
        }

    def _member_optimizers(self, i: int) -> dict:
        return self._member_adams(i, ("actor_opt", "critic_opt"))


SPEC = LearnerSpec(
    name="td3_bc",
    label="TD3_BC",
    learner=TD3BC,
    config=TD3BCConfig,
    presets=PRESETS,
    # the authors' CABI release, which produced the paper's CABI+TD3_BC numbers
    default_presets={"*": "cabi_code"},
    stacked=TD3BCSeeds,
    faster_stacked_in_fp32=True,
)
