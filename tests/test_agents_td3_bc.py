"""TD3_BC on one-step tasks whose answers are known.

The task: s ~ U[-1, 1]², one action, reward −(a − a*(s))² with a*(s) = 0.5·s₀, every
transition terminal, so Q(s, a) = r(s, a) exactly and the greedy action is a*(s).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from cabi_core.agents import Batch, TD3BCConfig, make_learner, resolve_config
from cabi_core.training.mixing import MixedSampler
from cabi_core.transitions import Transitions

torch.set_num_threads(1)


def optimum(obs: np.ndarray) -> np.ndarray:
    return 0.5 * obs[:, :1]


def bandit(n: int, behaviour: str, seed: int = 0) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    if behaviour == "uniform":
        act = rng.uniform(-1, 1, (n, 1))
    else:  # a noisy behaviour policy b(s) = −0.5·s₀, the opposite of the optimum
        act = np.clip(-0.5 * obs[:, :1] + 0.3 * rng.standard_normal((n, 1)), -1, 1)
    rew = -((act - optimum(obs)) ** 2)[:, 0]
    return Transitions(obs, act, rew, obs, np.ones(n))


def fit(data: Transitions, updates: int = 1000, **overrides):
    cfg = dict(hidden_dim=64, actor_lr=1e-3, critic_lr=1e-3, **overrides)
    agent = make_learner("td3_bc", 2, 1, cfg, seed=0)
    agent.prepare(data)
    sampler = MixedSampler(data, None, eta=1.0, batch_size=256, seed=0)
    torch.manual_seed(0)
    for _ in range(updates):
        agent.update(sampler.sample())
    return agent


TEST_OBS = np.random.default_rng(123).uniform(-1, 1, (500, 2)).astype(np.float32)


def test_finds_known_optimal_action():
    agent = fit(bandit(5000, "uniform"), alpha=100.0)
    err = np.abs(agent.act(TEST_OBS) - optimum(TEST_OBS))
    assert err.mean() < 0.06, err.mean()


def test_bc_dominates_at_large_inverse_alpha():
    """α → 0 (1/α large): the actor imitates the behaviour policy even though Q says otherwise;
    a large α lets Q pull it towards the optimum."""
    data = bandit(5000, "behaviour")
    behaviour = -0.5 * TEST_OBS[:, :1]
    bc_like = fit(data, alpha=1e-3).act(TEST_OBS)
    assert np.abs(bc_like - behaviour).mean() < 0.05
    greedy = fit(data, alpha=100.0).act(TEST_OBS)
    assert np.abs(greedy - optimum(TEST_OBS)).mean() < np.abs(greedy - behaviour).mean()
    assert np.abs(greedy - behaviour).mean() > 0.2


def test_states_normalised_with_real_statistics():
    data = bandit(1000, "uniform")
    shifted = Transitions(
        data.observations * 10 + 5, data.actions, data.rewards, data.next_observations * 10 + 5, data.terminals
    )
    agent = make_learner("td3_bc", 2, 1, None, seed=0)
    agent.prepare(shifted)
    np.testing.assert_allclose(agent.obs_mean.numpy(), shifted.observations.mean(0), rtol=1e-4)
    z = agent.normalize(torch.as_tensor(shifted.observations))
    assert abs(float(z.mean())) < 1e-4 and abs(float(z.std()) - 1) < 1e-2
    # the same statistics apply to any batch (imagined rows included) and in act()
    b = agent.preprocess(Batch.from_transitions(shifted))
    assert torch.allclose(b.next_observations, z, atol=1e-5)


def test_policy_delay_and_targets():
    agent = make_learner("td3_bc", 2, 1, {"hidden_dim": 32}, seed=0)
    batch = Batch.from_transitions(bandit(256, "uniform"))
    actor0 = [p.clone() for p in agent.actor.parameters()]
    m1 = agent.update(batch)
    assert "actor_loss" not in m1
    assert all(torch.equal(a, b) for a, b in zip(actor0, agent.actor.parameters(), strict=False))
    m2 = agent.update(batch)
    assert "actor_loss" in m2 and "bc_loss" in m2
    assert not all(torch.equal(a, b) for a, b in zip(actor0, agent.actor.parameters(), strict=False))


def test_authors_preset_updates_the_actor_on_odd_steps():
    """The authors' release reads its counter before incrementing it: the actor and the targets
    move on critic steps 1, 3, 5; TD3_BC's own code (preset paper) on 2, 4, 6."""
    batch = Batch.from_transitions(bandit(256, "uniform"))
    for preset, moved_on in (("cabi_code", [True, False, True, False]), ("paper", [False, True, False, True])):
        agent = make_learner("td3_bc", 2, 1, resolve_config("td3_bc", preset, hidden_dim=16), seed=0)
        for expected in moved_on:
            before = [p.clone() for p in agent.actor_target.parameters()]
            metrics = agent.update(batch)
            moved = not all(torch.equal(a, b) for a, b in zip(before, agent.actor_target.parameters(), strict=True))
            assert moved == expected == ("actor_loss" in metrics), preset


def test_authors_preset_normalises_with_the_sample_std():
    data = bandit(64, "uniform")
    for preset, ddof in (("cabi_code", 1), ("paper", 0)):
        agent = make_learner("td3_bc", 2, 1, preset, seed=0)
        agent.prepare(data)
        expected = data.observations.astype(np.float64).std(0, ddof=ddof) + 1e-3
        np.testing.assert_allclose(agent.obs_std.numpy(), expected, rtol=1e-6)


def test_presets_hidden_depth():
    def n_linear(agent):
        return sum(isinstance(m, torch.nn.Linear) for m in agent.actor.modules())

    assert n_linear(make_learner("td3_bc", 4, 2, "paper")) == 3  # 2 hidden + output
    assert n_linear(make_learner("td3_bc", 4, 2, "cabi_code")) == 4  # 3 hidden + output
    cfg = resolve_config("td3_bc")
    assert (cfg.alpha, cfg.policy_noise, cfg.noise_clip, cfg.policy_freq) == (2.5, 0.2, 0.5, 2)
    assert (cfg.discount, cfg.tau, cfg.actor_lr, cfg.normalize_states) == (0.99, 0.005, 3e-4, True)
    with pytest.raises(ValidationError):
        TD3BCConfig(alhpa=1.0)  # typos are errors


def test_an_optimiser_step_takes_its_own_parameters_gradient_alone():
    """``agents.base.step`` (every learner's step): the optimiser's parameters move exactly as a
    zero_grad / backward / step would move them, and the network the loss runs through (a critic
    under an actor's loss) gets no gradient, where backward leaves it one."""
    from torch import nn

    from cabi_core.agents.base import step

    torch.manual_seed(0)
    actor, critic = nn.Linear(3, 2), nn.Linear(2, 1)
    twin = nn.Linear(3, 2)
    twin.load_state_dict(actor.state_dict())
    x = torch.randn(8, 3)
    step(torch.optim.Adam(actor.parameters(), lr=0.1), critic(actor(x)).mean())
    assert all(p.grad is None for p in critic.parameters())
    opt = torch.optim.Adam(twin.parameters(), lr=0.1)
    opt.zero_grad()
    critic(twin(x)).mean().backward()
    opt.step()
    assert all(torch.equal(a, b) for a, b in zip(actor.parameters(), twin.parameters(), strict=True))
    assert critic.weight.grad is not None
