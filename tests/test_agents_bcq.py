"""BCQ on one-step tasks: its actions stay in the data's support and pick the best action there.

Every transition is terminal, so Q(s, a) = r(s, a) = −(a − a*)².
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cabi_core.agents import BCQConfig, make_learner, resolve_config
from cabi_core.training.mixing import MixedSampler
from cabi_core.transitions import Transitions

torch.set_num_threads(1)

SMALL = {"vae_hidden": (64, 64), "actor_hidden": (64, 64), "critic_hidden": (64, 64), "n_eval_candidates": 20}


def bandit(n: int, low: float, high: float, best: float, seed: int = 0) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    act = rng.uniform(low, high, (n, 1))
    rew = -((act - best) ** 2)[:, 0]
    return Transitions(obs, act, rew, obs, np.ones(n))


def fit(data: Transitions, updates: int = 1500, **overrides):
    agent = make_learner("bcq", 2, 1, {**SMALL, **overrides}, seed=0)
    agent.prepare(data)
    sampler = MixedSampler(data, None, eta=1.0, batch_size=256, seed=0)
    torch.manual_seed(0)
    for _ in range(updates):
        agent.update(sampler.sample())
    return agent


OBS = np.random.default_rng(7).uniform(-1, 1, (300, 2)).astype(np.float32)


def test_actions_stay_in_data_support():
    """Data actions lie in [−0.2, 0.2]; Q would like a* = 0.6 far outside. VAE samples stay in
    the support, the perturbation moves them towards higher Q by at most φ, so the policy ends
    near the data, not at Q's optimum."""
    agent = fit(bandit(4000, -0.2, 0.2, best=0.6))
    obs = torch.as_tensor(OBS)
    with torch.no_grad():
        samples = agent.vae.decode(obs.repeat_interleave(20, 0)).numpy()
    assert np.quantile(samples, 0.005) > -0.25 and np.quantile(samples, 0.995) < 0.25
    phi = agent.config.phi
    actions = agent.act(OBS)
    assert np.all(np.abs(actions) <= 0.25 + phi), actions.max()
    assert actions.mean() > np.median(samples) + 0.5 * phi  # perturbed towards larger Q
    # acting takes the candidate with the largest Q_1
    with torch.no_grad():
        q_act = agent.critic1(obs, torch.as_tensor(actions))
        cand = agent.candidates(obs, 20)
        q_cand = agent.critic1(obs.repeat_interleave(20, 0), cand.reshape(-1, 1)).view(-1, 20)
    assert float((q_act >= q_cand.max(1).values - 0.05).float().mean()) > 0.95


def test_picks_known_optimum_inside_support():
    """Data uniform on [−1, 1] (the VAE's clipped samples cover about ±0.4); a* = 0.3, away from
    the data mean 0: selection by Q among the candidates finds it."""
    agent = fit(bandit(4000, -1.0, 1.0, best=0.3))
    actions = agent.act(OBS)
    assert np.abs(actions - 0.3).mean() < 0.06, actions.mean()


def test_presets():
    paper, code = resolve_config("bcq", "paper"), resolve_config("bcq", "cabi_code")
    assert (paper.phi, code.phi) == (0.05, 0.001)
    assert paper.vae_hidden == code.vae_hidden == (750, 750)
    assert code.actor_hidden == code.critic_hidden == (400, 400)
    assert (paper.lmbda, paper.n_target_samples) == (0.75, 10)
    # both sources score 100 decoded actions when acting, and 10 in the critic's target
    assert (paper.n_eval_candidates, code.n_eval_candidates) == (100, 100)
    assert code.n_target_samples == 10 and (code.actor_lr, code.critic_lr, code.vae_lr) == (3e-4, 3e-4, 1e-3)
    assert (code.kl_weight, code.vae_loss_reduction) == (1.0, "sum")


def test_cabi_cells_default_to_the_authors_bcq():
    from cabi_core.pipeline.config import CellRequest

    door = CellRequest(task="door-human").resolve()
    assert (door.base, door.train.learner_preset, door.train.learner_overrides) == ("bcq", "cabi_code", {})
    pen = CellRequest(task="pen-human").resolve()
    assert pen.train.learner_overrides == {"kl_weight": 0.5}  # the authors' config note for pen-human
    mine = CellRequest(task="pen-human", overrides={"train": {"learner_overrides": {"kl_weight": 0.7}}}).resolve()
    assert mine.train.learner_overrides == {"kl_weight": 0.7}
    bcq_paper = CellRequest(task="door-human", overrides={"train": {"learner_preset": "paper"}}).resolve()
    assert (bcq_paper.train.learner_preset, bcq_paper.train.learner_overrides) == ("paper", {})
    with pytest.raises(ValueError, match="no preset"):
        CellRequest(task="door-human", overrides={"train": {"learner_preset": "nope"}}).resolve()
    agent = make_learner("bcq", 5, 3, "paper")
    assert agent.vae.latent_dim == 6  # 2 · |A|


def test_perturbation_bounded_by_phi():
    agent = make_learner("bcq", 2, 3, {**SMALL, "phi": 0.05}, seed=0)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.normal_(0, 10.0)  # saturate tanh
        a = torch.rand(100, 3) * 1.8 - 0.9
        out = agent.actor(torch.randn(100, 2), a)
    assert torch.all((out - a).abs() <= 0.05 + 1e-6)


def test_vae_loss_reductions():
    data = bandit(256, -1, 1, best=0.0)
    obs, act = torch.as_tensor(data.observations), torch.as_tensor(data.actions)
    for reduction in ("mean", "sum"):
        agent = make_learner("bcq", 2, 1, {**SMALL, "vae_loss_reduction": reduction}, seed=0)
        loss, recon = agent.vae_loss(obs, act)
        assert torch.isfinite(loss) and recon > 0
    assert BCQConfig().kl_weight == 0.5


def test_bf16_target_close_to_float32():
    """The opt-in bfloat16 target path: same networks, targets within bf16 rounding of fp32."""
    agent = make_learner(
        "bcq",
        4,
        2,
        {"vae_hidden": (128, 128), "actor_hidden": (64, 64), "critic_hidden": (64, 64), "bf16_target": True},
        seed=0,
    )
    obs = torch.randn(512, 4)
    z = torch.randn(512, 4).clamp(-0.5, 0.5)
    with torch.no_grad():
        a32 = agent.actor_target(obs, agent.vae.decode(obs, z))
        a16 = agent.actor_target(obs, agent.vae.decode(obs, z, bf16=True), bf16=True)
        q32, q16 = agent.critic1_target(obs, a32), agent.critic1_target(obs, a16, bf16=True)
    assert a16.dtype == q16.dtype == torch.float32
    assert float((a32 - a16).abs().max()) < 0.02
    assert float((q32 - q16).abs().max()) < 0.02 * float(q32.abs().max()) + 1e-3
    data = bandit(256, -1, 1, best=0.0)
    from cabi_core.agents import Batch

    metrics = agent.update(
        Batch.from_transitions(
            Transitions(
                np.c_[data.observations, data.observations],
                np.c_[data.actions, data.actions],
                data.rewards,
                np.c_[data.observations, data.observations],
                data.terminals,
            )
        )
    )
    assert all(torch.isfinite(v) for v in metrics.values())
