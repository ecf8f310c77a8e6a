"""A compact soft actor-critic: twin Q, tanh-Gaussian actor, learned temperature.

It trains the behaviour policy of the ``medium-replay`` recipe (:mod:`cabi_core.datasets.rebuilding.medium_replay`);
its final actor converts to an ``mlp-policy/1`` policy.
"""

from __future__ import annotations

import copy

import numpy as np

from cabi_core.datasets.rebuilding.behaviour_policies import MLPPolicy


def _mlp(inp: int, out: int, hidden: int):
    # why: torch only when SAC trains; `flows.rebuild`'s start and bad-input exits do without it
    import torch.nn as nn

    return nn.Sequential(
        nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out)
    )


class SAC:
    """Soft actor-critic (Haarnoja et al. 2018, v2 with automatic temperature)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        *,
        hidden: int = 256,
        lr: float = 3e-4,
        gamma: float = 0.99,
        tau: float = 0.005,
        seed: int = 0,
    ):
        # why: torch only when SAC trains; `flows.rebuild`'s start and bad-input exits do without it
        import torch

        torch.manual_seed(seed)
        self.torch = torch
        self.actor = _mlp(obs_dim, 2 * act_dim, hidden)
        self.q1, self.q2 = _mlp(obs_dim + act_dim, 1, hidden), _mlp(obs_dim + act_dim, 1, hidden)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self._q_params = [*self.q1.parameters(), *self.q2.parameters()]
        self.opt_q = torch.optim.Adam(self._q_params, lr=lr)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=lr)
        self.target_entropy = -float(act_dim)
        self.gamma, self.tau, self.act_dim = gamma, tau, act_dim

    def _dist(self, obs):
        out = self.actor(obs)
        mean, log_std = out[..., : self.act_dim], out[..., self.act_dim :].clamp(-20.0, 2.0)
        return mean, log_std

    def _sample(self, obs):
        torch = self.torch
        mean, log_std = self._dist(obs)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        a = torch.tanh(u)
        logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        logp = logp - (2 * (np.log(2) - u - torch.nn.functional.softplus(-2 * u))).sum(-1)
        return a, logp

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32)[None]
            if deterministic:
                return torch.tanh(self._dist(o)[0])[0].numpy()
            return self._sample(o)[0][0].numpy()

    def update(self, batch: dict[str, np.ndarray]) -> None:
        torch = self.torch
        o, a, r, o2, d = (torch.as_tensor(batch[k]) for k in ("obs", "act", "rew", "obs2", "done"))
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = self._sample(o2)
            x2 = torch.cat([o2, a2], -1)
            q_t = torch.min(self.q1_t(x2), self.q2_t(x2)).squeeze(-1) - alpha * logp2
            y = r + self.gamma * (1 - d) * q_t
        x = torch.cat([o, a], -1)
        loss_q = ((self.q1(x).squeeze(-1) - y) ** 2).mean() + ((self.q2(x).squeeze(-1) - y) ** 2).mean()
        self.opt_q.zero_grad()
        loss_q.backward()
        self.opt_q.step()
        # The actor loss needs dQ/da but not dQ/dθ_Q: freezing the critics skips their weight
        # gradients (about a tenth of the update's work) without changing any result, since
        # opt_q.zero_grad() would discard them before the next critic step anyway.
        for p in self._q_params:
            p.requires_grad_(False)
        a_new, logp = self._sample(o)
        xn = torch.cat([o, a_new], -1)
        q_new = torch.min(self.q1(xn), self.q2(xn)).squeeze(-1)
        loss_pi = (alpha * logp - q_new).mean()
        self.opt_actor.zero_grad()
        loss_pi.backward()
        self.opt_actor.step()
        for p in self._q_params:
            p.requires_grad_(True)
        loss_alpha = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.opt_alpha.zero_grad()
        loss_alpha.backward()
        self.opt_alpha.step()
        with torch.no_grad():
            for net, tgt in ((self.q1, self.q1_t), (self.q2, self.q2_t)):
                for p, pt in zip(net.parameters(), tgt.parameters(), strict=False):
                    pt.mul_(1 - self.tau).add_(self.tau * p)

    def to_policy(self, meta: dict | None = None):
        """The actor as an mlp-policy/1 ``MLPPolicy`` (tanh squash, state-dependent std)."""
        lin = [m for m in self.actor if hasattr(m, "weight")]
        f64 = lambda t: t.detach().double().numpy()  # noqa: E731
        w_out, b_out = f64(lin[-1].weight), f64(lin[-1].bias)
        k = self.act_dim
        obs_dim = lin[0].weight.shape[1]
        return MLPPolicy(
            hidden=[(f64(m.weight), f64(m.bias)) for m in lin[:-1]],
            w_mean=w_out[:k],
            b_mean=b_out[:k],
            w_log_std=w_out[k:],
            b_log_std=b_out[k:],
            obs_shift=np.zeros(obs_dim),
            obs_scale=np.ones(obs_dim),
            activation="relu",
            squash="tanh",
            log_std_range=(-20.0, 2.0),
            meta={"format": "mlp-policy/1", "source": "SAC trained by cabi (medium-replay recipe)", **(meta or {})},
        )
