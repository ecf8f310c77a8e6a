"""IQL: the expectile loss on known distributions, V's expectile of a known Q, the greedy action
on a one-step task, reward scaling and the presets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cabi_core.agents import Batch, make_learner, resolve_config
from cabi_core.agents.iql import expectile_loss
from cabi_core.training.mixing import MixedSampler
from cabi_core.transitions import Transitions

torch.set_num_threads(1)


def expectile(x: np.ndarray, tau: float) -> float:
    """Solve τ E[(x − v)+] = (1 − τ) E[(v − x)+] by bisection."""
    lo, hi = float(x.min()), float(x.max())
    for _ in range(100):
        v = 0.5 * (lo + hi)
        g = tau * np.maximum(x - v, 0).mean() - (1 - tau) * np.maximum(v - x, 0).mean()
        lo, hi = (v, hi) if g > 0 else (lo, v)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("tau", [0.5, 0.7, 0.9])
def test_expectile_loss_minimiser_is_the_expectile(tau):
    x = torch.as_tensor(np.random.default_rng(0).exponential(1.0, 20000))
    v = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([v], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = expectile_loss(x - v, tau)
        loss.backward()
        return loss

    opt.step(closure)
    assert abs(v.item() - expectile(x.numpy(), tau)) < 1e-4
    if tau == 0.5:
        assert abs(v.item() - x.mean().item()) < 1e-4
    if tau == 0.7:
        assert v.item() > x.mean().item()


def test_expectile_loss_weights():
    d = torch.tensor([2.0, -2.0])
    assert torch.isclose(expectile_loss(d, 0.7), torch.tensor((0.7 * 4 + 0.3 * 4) / 2))
    assert torch.isclose(expectile_loss(d[:1], 0.9), torch.tensor(0.9 * 4))
    assert torch.isclose(expectile_loss(d[1:], 0.9), torch.tensor(0.1 * 4))


def test_value_learns_expectile_of_known_q():
    """One fixed state, a ~ U[−1, 1], r = a, terminal: Q(s, a) = a and V(s) must converge to
    the τ-expectile of U[−1, 1]:  v = (1 − k) / (1 + k), k = √((1 − τ)/τ)  (0.2087 at τ = 0.7)."""
    rng = np.random.default_rng(0)
    n = 4000
    obs = np.zeros((n, 1), np.float32)
    act = rng.uniform(-1, 1, (n, 1))
    data = Transitions(obs, act, act[:, 0], obs, np.ones(n))
    agent = make_learner(
        "iql",
        1,
        1,
        {
            "hidden_dim": 64,
            "reward_scaling": "none",
            "critic_lr": 1e-3,
            "value_lr": 1e-3,
            "tau": 0.05,
            "max_steps": 1500,
        },
        seed=0,
    )
    sampler = MixedSampler(data, None, eta=1.0, batch_size=256, seed=0)
    for _ in range(1500):
        agent.update(sampler.sample())
    k = np.sqrt(0.3 / 0.7)
    with torch.no_grad():
        v = float(agent.value(torch.zeros(1, 1)))
    assert abs(v - (1 - k) / (1 + k)) < 0.04, v


def test_finds_known_optimal_action():
    """s ~ U[−1, 1]², a ~ U[−1, 1], r = −(a − 0.5 s₀)², terminal: AWR concentrates on a*(s)."""
    rng = np.random.default_rng(0)
    n = 5000
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 1))
    data = Transitions(obs, act, -((act - 0.5 * obs[:, :1]) ** 2)[:, 0], obs, np.ones(n))
    agent = make_learner(
        "iql",
        2,
        1,
        {
            "hidden_dim": 64,
            "beta": 10.0,
            "reward_scaling": "none",
            "actor_lr": 1e-3,
            "critic_lr": 1e-3,
            "value_lr": 1e-3,
            "actor_lr_schedule": "constant",
        },
        seed=0,
    )
    sampler = MixedSampler(data, None, eta=1.0, batch_size=256, seed=0)
    for _ in range(1500):
        agent.update(sampler.sample())
    test = np.random.default_rng(1).uniform(-1, 1, (500, 2)).astype(np.float32)
    err = np.abs(agent.act(test) - 0.5 * test[:, :1])
    assert err.mean() < 0.1, err.mean()


def test_reward_scaling_applies_to_every_row():
    """MuJoCo preset: r × 1000 / (max − min episode return), on real and imagined rows alike."""
    agent = make_learner("iql", 2, 1, "mujoco", seed=0)
    obs = np.zeros((4, 2), np.float32)
    data = Transitions(obs, np.zeros((4, 1)), np.ones(4), obs, np.zeros(4))
    with pytest.raises(ValueError):
        agent.prepare(data)  # needs episode returns
    agent.prepare(data, episode_returns=np.array([100.0, 600.0, 350.0]))
    assert agent.reward_scale == pytest.approx(2.0)
    b = agent.preprocess(Batch.from_transitions(data))
    assert torch.allclose(b.rewards, torch.full((4,), 2.0))
    adroit = make_learner("iql", 2, 1, "adroit", seed=0)
    adroit.prepare(data)
    assert adroit.reward_scale == 1.0


def test_presets_and_schedule():
    mj, ad = resolve_config("iql", "mujoco"), resolve_config("iql", "adroit")
    assert (mj.expectile, mj.beta, mj.actor_dropout, mj.reward_scaling) == (0.7, 3.0, 0.0, "return_range")
    assert (ad.expectile, ad.beta, ad.actor_dropout, ad.reward_scaling) == (0.7, 0.5, 0.1, "none")
    assert mj.normalize_states and not ad.normalize_states  # MuJoCo: our measured deviation (README, IQL)
    assert any(isinstance(m, torch.nn.Dropout) for m in make_learner("iql", 3, 2, "adroit").actor.modules())
    assert not any(isinstance(m, torch.nn.Dropout) for m in make_learner("iql", 3, 2, "mujoco").actor.modules())
    agent = make_learner("iql", 2, 1, {"hidden_dim": 16, "max_steps": 10, "reward_scaling": "none"}, seed=0)
    batch = Batch.from_transitions(
        Transitions(np.zeros((8, 2)), np.zeros((8, 1)), np.zeros(8), np.zeros((8, 2)), np.zeros(8))
    )
    lrs = []
    for _ in range(10):
        agent.update(batch)
        lrs.append(agent.actor_opt.param_groups[0]["lr"])
    assert lrs[4] == pytest.approx(3e-4 * 0.5 * (1 + np.cos(np.pi * 5 / 10)))
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12)
    assert agent.critic_opt.param_groups[0]["lr"] == 3e-4  # only the actor's lr decays


def test_dropout_off_when_acting():
    agent = make_learner("iql", 3, 2, "adroit", seed=0)
    obs = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32)
    np.testing.assert_array_equal(agent.act(obs), agent.act(obs))
    assert agent.actor.training  # back in training mode afterwards


def test_mujoco_preset_learns_the_same_in_any_observation_units(tmp_path, shared_dir):
    """Real hopper-expert rows (rebuilt from the TQC policy). Hopper's posture features (height,
    torso and joint angles, std 0.06–0.56) sit beside joint velocities (std up to ~6); on raw
    states IQL's networks under-used the posture features and the policy collapsed (measured:
    score 1.7 at 60k steps, 114 with normalised states at 100k). The MuJoCo preset learns on
    normalised states, so re-expressing each observation dimension in other units
    (s ↦ k·s + c per dimension) must leave the trained policy unchanged; on raw states the
    actions differ by 0.4 on average."""
    from cabi_core.datasets import load_dataset
    from cabi_core.datasets.rebuilding.recipes import rebuild

    policy = shared_dir / "policies" / "hopper-tqc.npz"
    if not policy.is_file():
        pytest.skip("hopper-tqc.npz missing")
    ds = load_dataset("hopper-expert", file=rebuild("hopper-expert", policy=policy, steps=1500, out=tmp_path).path)
    real = ds.transitions
    rng = np.random.default_rng(0)
    k = (10.0 ** rng.uniform(-0.5, 1.5, real.obs_dim)).astype(np.float32)
    c = rng.uniform(-5, 5, real.obs_dim).astype(np.float32)
    moved = Transitions(
        real.observations * k + c, real.actions, real.rewards, real.next_observations * k + c, real.terminals
    )

    def trained(data: Transitions):
        agent = make_learner("iql", real.obs_dim, real.act_dim, "mujoco", seed=0)
        agent.prepare(data, ds.episode_returns)
        sampler = MixedSampler(data, None, eta=1.0, batch_size=256, seed=0)
        for _ in range(200):
            agent.update(sampler.sample())
        return agent

    a, b = trained(real), trained(moved)
    obs = real.observations[::5]
    gap = np.abs(a.act(obs) - b.act(obs * k + c))
    # normalised: mean 0.002, max 0.015 (the std's +1e-3 and float32 rounding); raw: 0.4 and 1.5
    assert gap.mean() < 0.01 and gap.max() < 0.05, (gap.mean(), gap.max())
