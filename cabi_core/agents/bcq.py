"""BCQ, continuous (Fujimoto, Meger & Precup, 2019): batch-constrained Q-learning.

Three parts, updated in this order on every batch:

1. A conditional VAE G(a | s) models the data's actions: encoder E(s, a) → N(μ, σ), decoder
   D(s, z) → max_a · tanh(·); loss = reconstruction MSE + kl_weight · KL(N(μ, σ) ‖ N(0, I)).
   Sampling draws z ~ N(0, I) clipped to [−0.5, 0.5], which keeps samples near the data.
2. Twin critics with BCQ's soft clipped double-Q target over ``n_target_samples`` candidate next
   actions a'_k = ξ'(s', D(s', z_k)):
       y = r + γ (1 − d) max_k [λ min_j Q'_j(s', a'_k) + (1 − λ) max_j Q'_j(s', a'_k)]
3. A perturbation model ξ(s, a) = clip(a + φ · max_a · tanh(f(s, a)), ±max_a) trained to
   maximise Q_1(s, ξ(s, D(s, z))).  φ bounds how far the policy may move from the VAE's samples.

:class:`BCQSeeds` is the same update for S seeds at once (``stacked.py``): one update sequence
(:class:`BCQUpdate`) over the same loss functions (:func:`vae_loss_terms`,
:func:`soft_clipped_target`), reading and writing
:class:`BCQ`'s state format per seed.

Acting: decode ``n_eval_candidates`` actions per state, perturb them, take the one with the
largest Q_1. Presets:

- ``cabi_code`` — the authors' CABI release (offlinerl/config/algo/bcq_config.py and
                  offlinerl/algo/modelfree/bcq.py), which produced the paper's CABI+BCQ numbers:
                  φ = 0.001, ξ and Q 400×2, ξ/Q lr 3e-4, VAE lr 1e-3, KL weight 1.0 (0.5 on
                  pen-human, as their config notes) on sums over dimensions, 10 candidates in the
                  target, 100 at evaluation. The default of CABI cells.
- ``paper``     — the BCQ paper with its official code (sfujim/BCQ): φ = 0.05, ξ and Q 400-300,
                  lr 1e-3, KL weight 0.5 on element-wise means, 10 candidates in the target and
                  100 at evaluation (the official ``select_action`` scores 100 decoded actions).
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
    mlp_forward,
    soft_update,
    step,
    twin_critic_loss,
)
from cabi_core.agents.spec import LearnerSpec
from cabi_core.agents.stacked import SeedStack, StackedMLP
from cabi_core.hardware import autocast, host_randn


class BCQConfig(LearnerConfig):
    phi: float = 0.05
    lmbda: float = 0.75
    n_target_samples: int = 10
    n_eval_candidates: int = 100  # both sources score 100 decoded actions when acting
    vae_hidden: tuple[int, ...] = (750, 750)
    actor_hidden: tuple[int, ...] = (400, 300)
    critic_hidden: tuple[int, ...] = (400, 300)
    vae_lr: float = 1e-3
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    kl_weight: float = 0.5
    # "mean": losses averaged over batch and dimensions (official BCQ);
    # "sum": summed over action/latent dimensions, averaged over the batch (CABI code).
    vae_loss_reduction: Literal["mean", "sum"] = "mean"
    latent_clip: float = 0.5
    # Speed: run the hidden layers of the no-grad target computation (VAE decoder, target
    # perturbation and target critics over B·n candidate next actions, ~60% of an update's time)
    # in bfloat16; output layers, the φ-perturbation and everything with gradients stay float32.
    bf16_target: bool = False


PRESETS: dict[str, BCQConfig] = {
    "paper": BCQConfig(),
    "cabi_code": BCQConfig(
        phi=0.001,
        actor_hidden=(400, 400),
        critic_hidden=(400, 400),
        actor_lr=3e-4,
        critic_lr=3e-4,
        kl_weight=1.0,
        vae_loss_reduction="sum",
    ),
}

# Per-dataset changes a preset's source makes (merged under the user's own overrides).
DATASET_OVERRIDES: dict[str, dict[str, dict[str, float]]] = {
    "cabi_code": {"pen-human": {"kl_weight": 0.5}},
}


def vae_loss_terms(
    recon: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, act: torch.Tensor, c: BCQConfig, red: Reduction
) -> tuple[torch.Tensor, torch.Tensor]:
    """(reconstruction + kl_weight · KL, reconstruction), reduced as ``vae_loss_reduction`` says."""
    kl = -0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2))
    sq = (recon - act).pow(2)
    if c.vae_loss_reduction == "sum":
        recon_loss, kl_loss = red.mean(sq.sum(-1)), red.mean(kl.sum(-1))
    else:
        recon_loss, kl_loss = red.mean(sq), red.mean(kl)
    return recon_loss + c.kl_weight * kl_loss, recon_loss


def soft_clipped_target(
    tq1: torch.Tensor, tq2: torch.Tensor, rewards: torch.Tensor, terminals: torch.Tensor, c: BCQConfig
) -> torch.Tensor:
    """BCQ's target from the target critics over n candidates per state (row i·n + k is state
    i's k-th): λ min + (1 − λ) max of the twins, the best candidate, bootstrapped."""
    tq = c.lmbda * torch.min(tq1, tq2) + (1.0 - c.lmbda) * torch.max(tq1, tq2)
    tq = tq.view(*rewards.shape, c.n_target_samples).max(dim=-1).values
    return bellman_target(rewards, terminals, c.discount, tq)


class VAE(nn.Module):
    def __init__(
        self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], max_action: float, latent_clip: float
    ) -> None:
        super().__init__()
        self.latent_dim = 2 * act_dim
        self.encoder = mlp(obs_dim + act_dim, 2 * self.latent_dim, hidden)
        self.decoder = mlp(obs_dim + self.latent_dim, act_dim, hidden)
        self.max_action = max_action
        self.latent_clip = latent_clip

    def forward(self, obs: torch.Tensor, act: torch.Tensor):
        mean, log_std = self.encoder(torch.cat([obs, act], dim=-1)).chunk(2, dim=-1)
        log_std = log_std.clamp(-4.0, 15.0)
        std = log_std.exp()
        z = mean + std * host_randn(std)
        return self.decode(obs, z), mean, std

    def decode(self, obs: torch.Tensor, z: torch.Tensor | None = None, bf16: bool = False) -> torch.Tensor:
        if z is None:
            z = torch.randn(obs.shape[0], self.latent_dim).to(obs.device).clamp(-self.latent_clip, self.latent_clip)
        return self.max_action * torch.tanh(mlp_forward(self.decoder, torch.cat([obs, z], dim=-1), bf16))


class Perturbation(nn.Module):
    """ξ_φ(s, a): a bounded correction of a VAE sample."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], max_action: float, phi: float) -> None:
        super().__init__()
        self.net = mlp(obs_dim + act_dim, act_dim, hidden)
        self.max_action = max_action
        self.phi = phi

    def forward(self, obs: torch.Tensor, act: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        delta = self.phi * self.max_action * torch.tanh(mlp_forward(self.net, torch.cat([obs, act], dim=-1), bf16))
        return (act + delta).clamp(-self.max_action, self.max_action)


class Critic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        return mlp_forward(self.net, torch.cat([obs, act], dim=-1), bf16).squeeze(-1)


class BCQUpdate:
    """The BCQ update sequence (VAE → critics → perturbation → targets), written once over the
    reduction: :class:`BCQ` runs it with ``ONE_SEED`` on its modules, :class:`BCQSeeds` with
    ``PER_SEED`` on its stacked networks. A form says how its networks are called (``_vae_loss``,
    ``_decode``, ``_perturb``, ``_q``; ``target``: the no-grad target computation, which
    ``bf16_target`` may run in bfloat16) and where its noise comes from, drawn in this order: the
    VAE's reparameterisation, the target's latent samples, the perturbation step's."""

    config: BCQConfig
    total_updates: int
    actor: nn.Module
    actor_target: nn.Module
    critic1: nn.Module
    critic2: nn.Module
    critic1_target: nn.Module
    critic2_target: nn.Module
    vae_opt: torch.optim.Optimizer
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer

    def _vae_loss(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _decode(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        raise NotImplementedError

    def _perturb(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor, target: bool = False) -> torch.Tensor:
        raise NotImplementedError

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor, target: bool = False) -> torch.Tensor:
        raise NotImplementedError

    def _update(self, b: Batch, red: Reduction) -> dict[str, torch.Tensor]:
        """One step on the preprocessed batch ``b``."""
        c = self.config
        self.total_updates += 1

        # 1. Generative model of the behaviour policy.
        vae_loss, recon_loss = self._vae_loss(b.observations, b.actions)
        step(self.vae_opt, red.total(vae_loss))

        # 2. Critics: soft clipped double Q, max over n sampled candidate next actions.
        with torch.no_grad():
            next_obs = b.next_observations.repeat_interleave(c.n_target_samples, dim=-2)  # (…, B·n, obs)
            next_act = self._perturb(self.actor_target, next_obs, self._decode(next_obs, target=True), target=True)
            tq1 = self._q(self.critic1_target, next_obs, next_act, target=True)
            tq2 = self._q(self.critic2_target, next_obs, next_act, target=True)
            target_q = soft_clipped_target(tq1, tq2, b.rewards, b.terminals, c)
        q1 = self._q(self.critic1, b.observations, b.actions)
        q2 = self._q(self.critic2, b.observations, b.actions)
        critic_loss = twin_critic_loss(q1, q2, target_q, red)
        step(self.critic_opt, red.total(critic_loss))

        # 3. Perturbation model: improve the VAE's samples by Q_1, within ±φ.
        with torch.no_grad():
            sampled = self._decode(b.observations)
        actor_loss = -red.mean(
            self._q(self.critic1, b.observations, self._perturb(self.actor, b.observations, sampled))
        )
        step(self.actor_opt, red.total(actor_loss))

        for target, source in (
            (self.critic1_target, self.critic1),
            (self.critic2_target, self.critic2),
            (self.actor_target, self.actor),
        ):
            soft_update(target, source, c.tau)
        return {
            "vae_loss": vae_loss.detach(),
            "recon_loss": recon_loss.detach(),
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q1": red.mean(q1.detach()),
        }


class BCQ(BCQUpdate, Learner):
    name: ClassVar[str] = "bcq"
    config: BCQConfig

    def __init__(self, obs_dim: int, act_dim: int, config: BCQConfig | None = None) -> None:
        super().__init__(obs_dim, act_dim, config or BCQConfig())
        c = self.config
        self.vae = VAE(obs_dim, act_dim, c.vae_hidden, c.max_action, c.latent_clip)
        self.actor = Perturbation(obs_dim, act_dim, c.actor_hidden, c.max_action, c.phi)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic1 = Critic(obs_dim, act_dim, c.critic_hidden)
        self.critic2 = Critic(obs_dim, act_dim, c.critic_hidden)
        self.critic1_target = copy.deepcopy(self.critic1)
        self.critic2_target = copy.deepcopy(self.critic2)
        self.vae_opt = torch.optim.Adam(self.vae.parameters(), lr=c.vae_lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.critic_opt = torch.optim.Adam([*self.critic1.parameters(), *self.critic2.parameters()], lr=c.critic_lr)

    def vae_loss(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        recon, mean, std = self.vae(obs, act)
        return vae_loss_terms(recon, mean, std, act, self.config, ONE_SEED)

    _vae_loss = vae_loss

    def _decode(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        return self.vae.decode(obs, bf16=target and self.config.bf16_target)

    def _perturb(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor, target: bool = False) -> torch.Tensor:
        return net(obs, act, bf16=target and self.config.bf16_target)

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor, target: bool = False) -> torch.Tensor:
        return net(obs, act, bf16=target and self.config.bf16_target)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        return self._update(self.preprocess(batch), ONE_SEED)

    def candidates(self, obs: torch.Tensor, n: int) -> torch.Tensor:
        """n perturbed VAE samples per state, (B, n, act_dim) (normalised observations)."""
        rep = obs.repeat_interleave(n, dim=0)
        return self.actor(rep, self.vae.decode(rep)).view(obs.shape[0], n, -1)

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        n = self.config.n_eval_candidates
        cand = self.candidates(obs, n)  # (B, n, A)
        q = self.critic1(obs.repeat_interleave(n, dim=0), cand.reshape(-1, self.act_dim)).view(-1, n)
        best = q.argmax(dim=1)
        return cand[torch.arange(obs.shape[0], device=obs.device), best]


class BCQSeeds(BCQUpdate, SeedStack):
    """S BCQ seeds trained together (the contract is :class:`SeedStack`'s). Each seed's Generator
    supplies the three noises the single learner draws from the global RNG, in the single update's
    order: the VAE's reparameterisation (B, L), the target's latent samples (B·n, L), the
    perturbation step's latent samples (B, L). In fp32 the config's ``bf16_target`` is honoured
    exactly as the single learner does it (hidden layers of the no-grad target computation only).
    """

    name: ClassVar[str] = "bcq"
    single: ClassVar[type] = BCQ

    def __init__(self, learners: Sequence[BCQ], generators: Sequence[torch.Generator], precision: str = "fp32") -> None:
        self._adopt(learners, generators, precision)
        c = self.config
        self.latent_dim = learners[0].vae.latent_dim

        def stack(get) -> StackedMLP:
            return StackedMLP.from_mlps([get(member) for member in learners])

        self.encoder, self.decoder = stack(lambda member: member.vae.encoder), stack(lambda member: member.vae.decoder)
        self.actor, self.actor_target = (
            stack(lambda member: member.actor.net),
            stack(lambda member: member.actor_target.net),
        )
        self.critic1, self.critic2 = stack(lambda member: member.critic1.net), stack(lambda member: member.critic2.net)
        self.critic1_target = stack(lambda member: member.critic1_target.net)
        self.critic2_target = stack(lambda member: member.critic2_target.net)
        # the single learner's parameter orders: vae = encoder then decoder; critics 1 then 2
        self.vae_opt = torch.optim.Adam([*self.encoder.parameters(), *self.decoder.parameters()], lr=c.vae_lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.critic_opt = torch.optim.Adam([*self.critic1.parameters(), *self.critic2.parameters()], lr=c.critic_lr)
        self._load_adams(learners, ("vae_opt", "actor_opt", "critic_opt"))

    def _net(self, net: nn.Module, x: torch.Tensor, target: bool = False) -> torch.Tensor:
        if self.precision == "bf16":
            with autocast(self.device):
                return net(x).float()
        return net(x, bf16_hidden=target and self.config.bf16_target)

    def _noise(self, rows: int, clip: bool) -> torch.Tensor:
        z = torch.stack([torch.randn((rows, self.latent_dim), generator=g) for g in self.generators]).to(self.device)
        return z.clamp(-self.config.latent_clip, self.config.latent_clip) if clip else z

    def _decode(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        z = self._noise(obs.shape[1], clip=True)
        return self.config.max_action * torch.tanh(self._net(self.decoder, torch.cat([obs, z], -1), target))

    def _perturb(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor, target: bool = False) -> torch.Tensor:
        c = self.config
        delta = c.phi * c.max_action * torch.tanh(self._net(net, torch.cat([obs, act], -1), target))
        return (act + delta).clamp(-c.max_action, c.max_action)

    def _q(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor, target: bool = False) -> torch.Tensor:
        return self._net(net, torch.cat([obs, act], -1), target).squeeze(-1)

    def _vae_loss(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self._net(self.encoder, torch.cat([obs, act], -1)).chunk(2, dim=-1)
        std = log_std.clamp(-4.0, 15.0).exp()
        z = mean + std * self._noise(obs.shape[1], clip=False)
        recon = self.config.max_action * torch.tanh(self._net(self.decoder, torch.cat([obs, z], -1)))
        return vae_loss_terms(recon, mean, std, act, self.config, PER_SEED)  # (S,) each

    def update(self, batches: Sequence[Batch]) -> dict[str, torch.Tensor]:
        """One BCQ step for every seed; per-seed metrics of shape (S,). Each loss is a per-seed mean
        summed over seeds, so each seed gets exactly its own gradient."""
        return self._update(self._stack(batches), PER_SEED)

    def _member_modules(self, i: int) -> dict:
        vae = {**self.encoder.member_state(i, prefix="encoder."), **self.decoder.member_state(i, prefix="decoder.")}
        return {
            "vae": vae,
            **{
                name: getattr(self, name).member_state(i, prefix="net.")
                for name in ("actor", "actor_target", "critic1", "critic2", "critic1_target", "critic2_target")
            },
        }

    def _member_optimizers(self, i: int) -> dict:
        return self._member_adams(i, ("vae_opt", "actor_opt", "critic_opt"))


SPEC = LearnerSpec(
    name="bcq",
    label="BCQ",
    learner=BCQ,
    config=BCQConfig,
    presets=PRESETS,
    # the authors' CABI release, which produced the paper's CABI+BCQ numbers
    default_presets={"*": "cabi_code"},
    stacked=BCQSeeds,
    # its matmuls are already large (B·n candidate rows through 750-wide layers): the fp32 stack
    # measured 0.76-0.84x the plain layout (benchmarks/learner_throughput.py --learners bcq
    # --obs-dim 39 --act-dim 28); only its bf16 stack is faster (1.7-1.9x)
    faster_stacked_in_fp32=False,
    quick_overrides={"vae_hidden": [64, 64], "actor_hidden": [64, 64], "critic_hidden": [64, 64]},
    dataset_overrides=DATASET_OVERRIDES,
)
