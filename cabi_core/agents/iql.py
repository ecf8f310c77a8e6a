"""IQL (Kostrikov, Nair & Levine, 2022): implicit Q-learning, following the official defaults.

Three networks, updated in this order on every batch (the official update order):

1. V(s) by expectile regression towards the target critics: minimise
       L_τ(min_j Q'_j(s, a) − V(s)),   L_τ(u) = |τ − 1(u < 0)| · u²
   so V approximates an upper expectile of Q over the data's actions, never querying
   actions outside the data.
2. The actor by advantage-weighted regression (β the inverse temperature):
       maximise  mean exp(min(β (min_j Q'_j(s, a) − V(s)), log 100)) · log π(a | s)
   π(a | s) = N(tanh(f(s)), exp(log σ)) with a state-independent log σ ∈ [−5, 2]; the actor lr is
   cosine-decayed to 0 over ``max_steps``; dropout on the actor's hidden layers is a setting.
3. Twin critics by TD regression onto r + γ (1 − d) V(s'); Polyak-averaged target critics.

The policy acts with the Gaussian's mean. Presets (official IQL configs, one deviation):

- ``mujoco`` — τ = 0.7, β = 3.0, no dropout, rewards × 1000 / (max − min episode return),
  **states normalised** with the real data's mean/std (default).
- ``adroit`` — τ = 0.7, β = 0.5, actor dropout 0.1, rewards unscaled, raw states (as official).

**Deviation (measured):** the official code feeds MuJoCo states raw; CORL's IQL and our
TD3_BC normalise them. Hopper's posture features (height, torso and joint angles, std 0.06–0.56)
sit beside joint velocities (std up to ~6). On raw states the learned policy responded 2–4× less
than the expert to height and angles (per std of each feature), fell during the start-up and
decayed (rebuilt hopper-expert, seed 0, 100k steps: 32.8 at 10k, 1.7 at 60k, 21.7 at 100k); with
normalised states the same run reached 93.6 at 80k and 114.3 at 100k. ``normalize_states=False``
restores the official behaviour. The Adroit preset keeps raw states (official; not re-measured).

:class:`IQLSeeds` is the same update for S seeds at once (``stacked.py``): one update sequence
(:class:`IQLUpdate`) over the same loss functions, reading and writing :class:`IQL`'s state format per seed; actor dropout (the Adroit
preset) is not stacked.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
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
)
from cabi_core.agents.spec import LearnerSpec
from cabi_core.agents.stacked import (
    SeedStack,
    StackedMLP,
    from_members,
    to_member,
)
from cabi_core.hardware import autocast

EXP_ADV_MAX = 100.0


class IQLConfig(LearnerConfig):
    expectile: float = 0.7
    beta: float = 3.0  # inverse temperature of the advantage weights ("temperature" in the official code)
    actor_dropout: float = 0.0
    hidden_dim: int = 256
    n_hidden: int = 2
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    actor_lr_schedule: Literal["cosine", "constant"] = "cosine"
    max_steps: int = 1_000_000  # length of the cosine schedule: set it to the run's step count
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    reward_scaling: Literal["none", "return_range"] = "return_range"
    # Deviation from the official code (see the module docstring): normalised states on MuJoCo.
    normalize_states: bool = True


PRESETS: dict[str, IQLConfig] = {
    "mujoco": IQLConfig(),
    "adroit": IQLConfig(beta=0.5, actor_dropout=0.1, reward_scaling="none", normalize_states=False),
}


def expectile_loss(diff: torch.Tensor, expectile: float, red: Reduction = ONE_SEED) -> torch.Tensor:
    """Mean asymmetric squared loss |τ − 1(u < 0)| u² of u = target − prediction.

    Its minimiser over a constant prediction is the τ-expectile of the target's distribution.
    """
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return red.mean(weight * diff.pow(2))


def awr_weights(adv: torch.Tensor, beta: float) -> torch.Tensor:
    """exp(β · advantage), capped at ``EXP_ADV_MAX``."""
    return torch.exp(adv * beta).clamp(max=EXP_ADV_MAX)


def awr_loss(weights: torch.Tensor, log_prob: torch.Tensor, red: Reduction) -> torch.Tensor:
    return -red.mean(weights * log_prob)


def td_critic_loss(q1: torch.Tensor, q2: torch.Tensor, td_target: torch.Tensor, red: Reduction) -> torch.Tensor:
    """Both critics' squared TD error, averaged together."""
    return red.mean((q1 - td_target).pow(2) + (q2 - td_target).pow(2))


class GaussianActor(nn.Module):
    def __init__(
        self, obs_dim: int, act_dim: int, hidden: list[int], dropout: float, log_std_min: float, log_std_max: float
    ) -> None:
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden, dropout=dropout)
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = torch.tanh(self.net(obs))
        std = self.log_std.clamp(self.log_std_min, self.log_std_max).exp()
        return torch.distributions.Normal(mean, std.expand_as(mean))


class Critic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


class Value(nn.Module):
    def __init__(self, obs_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class IQLUpdate:
    """The IQL update sequence (value → actor → critics → targets), written once over the
    reduction: :class:`IQL` runs it with ``ONE_SEED`` on its modules, :class:`IQLSeeds` with
    ``PER_SEED`` on its stacked networks. A form says only how its networks are called
    (``_value``, ``_q``, ``_policy``); IQL draws no random numbers in its update."""

    config: IQLConfig
    total_updates: int
    critic1: nn.Module
    critic2: nn.Module
    critic1_target: nn.Module
    critic2_target: nn.Module
    actor_opt: torch.optim.Optimizer
    value_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    actor_sched: torch.optim.lr_scheduler.LRScheduler

    def _value(self, obs: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _policy(self, obs: torch.Tensor) -> torch.distributions.Normal:
        raise NotImplementedError

    def _update(self, b: Batch, red: Reduction) -> dict[str, torch.Tensor]:
        """One step on the preprocessed batch ``b``."""
        c = self.config
        self.total_updates += 1
        with torch.no_grad():
            target_q = torch.min(
                self._q(self.critic1_target, b.observations, b.actions),
                self._q(self.critic2_target, b.observations, b.actions),
            )

        # 1. Value: expectile regression onto the target critics.
        value_loss = expectile_loss(target_q - self._value(b.observations), c.expectile, red)
        step(self.value_opt, red.total(value_loss))

        # 2. Actor: advantage-weighted regression with the updated value.
        with torch.no_grad():
            adv = target_q - self._value(b.observations)
            weights = awr_weights(adv, c.beta)
        log_prob = self._policy(b.observations).log_prob(b.actions).sum(-1)
        actor_loss = awr_loss(weights, log_prob, red)
        step(self.actor_opt, red.total(actor_loss))
        self.actor_sched.step()

        # 3. Critics: TD regression onto r + γ (1 − d) V(s').
        with torch.no_grad():
            td_target = bellman_target(b.rewards, b.terminals, c.discount, self._value(b.next_observations))
        q1 = self._q(self.critic1, b.observations, b.actions)
        q2 = self._q(self.critic2, b.observations, b.actions)
        critic_loss = td_critic_loss(q1, q2, td_target, red)
        step(self.critic_opt, red.total(critic_loss))

        soft_update(self.critic1_target, self.critic1, c.tau)
        soft_update(self.critic2_target, self.critic2, c.tau)
        return {
            "value_loss": value_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "critic_loss": critic_loss.detach(),
            "adv_mean": red.mean(adv),
            "q1": red.mean(q1.detach()),
        }


class IQL(IQLUpdate, Learner):
    name: ClassVar[str] = "iql"
    config: IQLConfig

    def __init__(self, obs_dim: int, act_dim: int, config: IQLConfig | None = None) -> None:
        super().__init__(obs_dim, act_dim, config or IQLConfig())
        c = self.config
        hidden = [c.hidden_dim] * c.n_hidden
        self.actor = GaussianActor(obs_dim, act_dim, hidden, c.actor_dropout, c.log_std_min, c.log_std_max)
        self.value = Value(obs_dim, hidden)
        self.critic1 = Critic(obs_dim, act_dim, hidden)
        self.critic2 = Critic(obs_dim, act_dim, hidden)
        self.critic1_target = copy.deepcopy(self.critic1)
        self.critic2_target = copy.deepcopy(self.critic2)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=c.value_lr)
        self.critic_opt = torch.optim.Adam([*self.critic1.parameters(), *self.critic2.parameters()], lr=c.critic_lr)
        t_max = c.max_steps if c.actor_lr_schedule == "cosine" else 10**12
        self.actor_sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.actor_opt, T_max=max(1, t_max))

    def _value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(obs)

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return net(obs, act)

    def _policy(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return self.actor(obs)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        return self._update(self.preprocess(batch), ONE_SEED)

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs).mean


class IQLSeeds(IQLUpdate, SeedStack):
    """S IQL seeds trained together (the contract is :class:`SeedStack`'s). IQL draws no random
    numbers in its update, so the generators only travel with the seeds."""

    name: ClassVar[str] = "iql"
    single: ClassVar[type] = IQL

    def __init__(self, learners: Sequence[IQL], generators: Sequence[torch.Generator], precision: str = "fp32") -> None:
        self._adopt(learners, generators, precision)
        c = self.config
        if c.actor_dropout > 0:
            raise ValueError("stacked IQL has no actor dropout yet (the adroit preset); train those seeds singly")

        def stack(attr: str) -> StackedMLP:
            return StackedMLP.from_mlps([getattr(member, attr).net for member in learners])

        self.actor, self.value = stack("actor"), stack("value")
        self.log_std = nn.Parameter(
            from_members([member.actor.log_std.detach() for member in learners], torch.empty(len(learners), 1, 1))
        )  # (S, 1, act)
        self.critic1, self.critic2 = stack("critic1"), stack("critic2")
        self.critic1_target, self.critic2_target = stack("critic1_target"), stack("critic2_target")
        # the single actor's parameter order: its own log_std first, then the network's
        self.actor_opt = torch.optim.Adam([self.log_std, *self.actor.parameters()], lr=c.actor_lr)
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=c.value_lr)
        self.critic_opt = torch.optim.Adam([*self.critic1.parameters(), *self.critic2.parameters()], lr=c.critic_lr)
        t_max = c.max_steps if c.actor_lr_schedule == "cosine" else 10**12
        self.actor_sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.actor_opt, T_max=max(1, t_max))
        self._load_adams(learners, ("actor_opt", "value_opt", "critic_opt"))
        self.actor_sched.load_state_dict(learners[0].actor_sched.state_dict())

    def _net(self, net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        with autocast(self.device, enabled=self.precision == "bf16"):
            out = net(x)
        return out.float()

    def _value(self, obs: torch.Tensor) -> torch.Tensor:
        return self._net(self.value, obs).squeeze(-1)

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self._net(net, torch.cat([obs, act], dim=-1)).squeeze(-1)

    def _policy(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = torch.tanh(self._net(self.actor, obs))
        std = self.log_std.clamp(self.config.log_std_min, self.config.log_std_max).exp()
        return torch.distributions.Normal(mean, std.expand_as(mean))

    def update(self, batches: Sequence[Batch]) -> dict[str, torch.Tensor]:
        """One IQL step for every seed; per-seed metrics of shape (S,)."""
        return self._update(self._stack(batches), PER_SEED)

    def _member_modules(self, i: int) -> dict:
        actor = {**self.actor.member_state(i, prefix="net."), "log_std": to_member(self.log_std.detach(), i)}
        return {
            "actor": actor,
            **{
                name: getattr(self, name).member_state(i, prefix="net.")
                for name in ("value", "critic1", "critic2", "critic1_target", "critic2_target")
            },
        }

    def _member_optimizers(self, i: int) -> dict:
        return {
            **self._member_adams(i, ("actor_opt", "value_opt", "critic_opt")),
            "actor_sched": self.actor_sched.state_dict(),
        }


SPEC = LearnerSpec(
    name="iql",
    label="IQL",
    learner=IQL,
    config=IQLConfig,
    presets=PRESETS,
    # not in the authors' code: the official config of the domain (Adroit's temperature and dropout differ)
    default_presets={"*": "mujoco", "adroit": "adroit"},
    stacked=IQLSeeds,
    faster_stacked_in_fp32=True,
)
