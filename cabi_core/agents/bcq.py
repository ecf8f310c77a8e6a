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

Acting: decode ``n_eval_candidates`` actions per state, perturb them, take the one with the
largest Q_1. Presets:

- ``paper``     — the BCQ paper/official code: φ = 0.05, ξ and Q 400-300, lr 1e-3, KL weight 0.5
                  on element-wise means, 10 candidates at evaluation (default).
- ``cabi_code`` — the authors' CABI release: φ = 0.001, ξ and Q 400×2, ξ/Q lr 3e-4, KL weight
                  1.0 on sums over dimensions, 100 candidates at evaluation.
"""

from __future__ import annotations

import copy
from typing import ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from cabi_core.agents.base import Batch, Learner, LearnerConfig, mlp, mlp_forward, soft_update


class BCQConfig(LearnerConfig):
    phi: float = 0.05
    lmbda: float = 0.75
    n_target_samples: int = 10
    n_eval_candidates: int = 10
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
        n_eval_candidates=100,
    ),
}


class VAE(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], max_action: float,
                 latent_clip: float) -> None:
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
        z = mean + std * torch.randn_like(std)
        return self.decode(obs, z), mean, std

    def decode(self, obs: torch.Tensor, z: torch.Tensor | None = None, bf16: bool = False) -> torch.Tensor:
        if z is None:
            z = torch.randn(obs.shape[0], self.latent_dim).clamp(-self.latent_clip, self.latent_clip)
        return self.max_action * torch.tanh(mlp_forward(self.decoder, torch.cat([obs, z], dim=-1), bf16))


class Perturbation(nn.Module):
    """ξ_φ(s, a): a bounded correction of a VAE sample."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], max_action: float,
                 phi: float) -> None:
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


class BCQ(Learner):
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
        self.critic_opt = torch.optim.Adam(
            [*self.critic1.parameters(), *self.critic2.parameters()], lr=c.critic_lr
        )

    def vae_loss(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        recon, mean, std = self.vae(obs, act)
        kl = -0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2))
        sq = (recon - act).pow(2)
        if self.config.vae_loss_reduction == "sum":
            recon_loss, kl_loss = sq.sum(-1).mean(), kl.sum(-1).mean()
        else:
            recon_loss, kl_loss = sq.mean(), kl.mean()
        return recon_loss + self.config.kl_weight * kl_loss, recon_loss

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        b = self.preprocess(batch)
        self.total_updates += 1

        # 1. Generative model of the behaviour policy.
        vae_loss, recon_loss = self.vae_loss(b.observations, b.actions)
        self.vae_opt.zero_grad(set_to_none=True)
        vae_loss.backward()
        self.vae_opt.step()

        # 2. Critics: soft clipped double Q, max over n sampled candidate next actions.
        with torch.no_grad():
            n, bsz = c.n_target_samples, len(b)
            next_obs = b.next_observations.repeat_interleave(n, dim=0)  # (B·n, obs), row i → state i // n
            lp = c.bf16_target
            next_act = self.actor_target(next_obs, self.vae.decode(next_obs, bf16=lp), bf16=lp)
            tq1 = self.critic1_target(next_obs, next_act, bf16=lp)
            tq2 = self.critic2_target(next_obs, next_act, bf16=lp)
            tq = c.lmbda * torch.min(tq1, tq2) + (1.0 - c.lmbda) * torch.max(tq1, tq2)
            tq = tq.view(bsz, n).max(dim=1).values
            target_q = b.rewards + c.discount * (1.0 - b.terminals) * tq
        q1 = self.critic1(b.observations, b.actions)
        q2 = self.critic2(b.observations, b.actions)
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # 3. Perturbation model: improve the VAE's samples by Q_1, within ±φ.
        with torch.no_grad():
            sampled = self.vae.decode(b.observations)
        actor_loss = -self.critic1(b.observations, self.actor(b.observations, sampled)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        soft_update(self.critic1_target, self.critic1, c.tau)
        soft_update(self.critic2_target, self.critic2, c.tau)
        soft_update(self.actor_target, self.actor, c.tau)
        return {
            "vae_loss": vae_loss.detach(),
            "recon_loss": recon_loss.detach(),
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q1": q1.detach().mean(),
        }

    def candidates(self, obs: torch.Tensor, n: int) -> torch.Tensor:
        """n perturbed VAE samples per state, (B, n, act_dim) (normalised observations)."""
        rep = obs.repeat_interleave(n, dim=0)
        return self.actor(rep, self.vae.decode(rep)).view(obs.shape[0], n, -1)

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        n = self.config.n_eval_candidates
        cand = self.candidates(obs, n)  # (B, n, A)
        q = self.critic1(obs.repeat_interleave(n, dim=0), cand.reshape(-1, self.act_dim)).view(-1, n)
        best = q.argmax(dim=1)
        return cand[torch.arange(obs.shape[0]), best]
