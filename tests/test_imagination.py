"""Imagination: the double check keeps exactly the k % it should, and rejects planted errors."""

import copy

import numpy as np
import pytest
import torch

from cabi_core.imagination import (
    ImaginationConfig,
    ImaginationModels,
    imagine,
    imagine_together,
    penalty_uncertainty,
    shares_rollouts,
)
from cabi_core.methods import method_label, names_own_k, parse_method, split_method, takes_k
from cabi_core.models.cvae import CVAEConfig, fit_rollout_policy
from cabi_core.models.dynamics import DynamicsConfig, DynamicsModel, GaussianEnsemble, fit_dynamics
from cabi_core.reporting.metrics import true_one_step_errors
from cabi_core.transitions import Transitions
from tests.helpers import linear_gaussian, linear_step

DYN = DynamicsConfig(ensemble_size=4, num_elites=3, hidden_layers=2, hidden_units=64, epochs=25)
POL = CVAEConfig(hidden_units=64, max_steps=600, eval_every=200)


@pytest.fixture(scope="module")
def setup():
    data = linear_gaussian(3000, noise=0.02, seed=0)
    fwd, _ = fit_dynamics(data, "forward", DYN, seed=0)
    bwd, _ = fit_dynamics(data, "backward", DYN, seed=1)
    pf, _ = fit_rollout_policy(data, "forward", 1.0, POL, seed=2)
    pb, _ = fit_rollout_policy(data, "backward", 1.0, POL, seed=3)
    return data, ImaginationModels(fwd, bwd, pf, pb)


def cfg(method: str, **kw) -> ImaginationConfig:
    base = {"rollout_batch": 500, "rounds": 1, "capacity": 10**6}
    base.update(kw)
    return ImaginationConfig(**parse_method(method), **base)


def groups(buf):
    key = buf.extras["direction"].astype(int) * 100 + buf.extras["step"].astype(int)
    return {k: np.flatnonzero(key == k) for k in np.unique(key)}


def test_double_check_keeps_exactly_the_k_percent_lowest_deviation(setup):
    data, models = setup
    everything = imagine(data, models, cfg("bomi"), seed=7)
    kept = imagine(data, models, cfg("cabi", keep_percent=20), seed=7)
    assert len(everything) == 2 * 3 * 500 and len(kept) == 2 * 3 * 100
    all_groups, kept_groups = groups(everything), groups(kept)
    assert set(all_groups) == set(kept_groups) == {1, 2, 3, 101, 102, 103}
    for key, rows in all_groups.items():
        dev_all = everything.extras["deviation"][rows]
        dev_kept = kept.extras["deviation"][kept_groups[key]]
        assert len(dev_kept) == 100
        np.testing.assert_allclose(np.sort(dev_kept), np.sort(dev_all)[:100])
        # the kept rows are the very same samples (same seed, same rollouts)
        chosen = rows[np.argsort(dev_all, kind="stable")[:100]]
        np.testing.assert_allclose(
            np.sort(kept.next_observations[kept_groups[key]], axis=0),
            np.sort(everything.next_observations[chosen], axis=0),
        )


def test_planted_model_errors_are_rejected(setup):
    data, models = setup
    spoiled = copy.deepcopy(models.forward_model)
    bad = spoiled.elites[1:]  # two of the three elites predict next states 0.3 off
    with torch.no_grad():
        for m in bad:
            spoiled.network.head.bias[m, 0, :3] += 0.3
    planted = ImaginationModels(spoiled, models.backward_model, models.forward_policy, models.backward_policy)
    c = {"forward_horizon": 1, "backward_horizon": 1, "rollout_batch": 3000}
    unchecked = imagine(data, planted, cfg("bomi", **c), seed=1)
    checked = imagine(data, planted, cfg("cabi", keep_percent=20, **c), seed=1)
    fwd_u = unchecked.take(unchecked.extras["direction"] == 0)
    fwd_c = checked.take(checked.extras["direction"] == 0)
    share_bad_u = np.isin(fwd_u.extras["elite"], bad).mean()
    share_bad_c = np.isin(fwd_c.extras["elite"], bad).mean()
    assert share_bad_u == pytest.approx(2 / 3, abs=0.05)
    assert share_bad_c < 0.05, share_bad_c
    err_u, _ = true_one_step_errors(fwd_u, linear_step)
    err_c, _ = true_one_step_errors(fwd_c, linear_step)
    assert err_c.mean() < 0.5 * err_u.mean()


def test_backward_rollouts_are_forward_time_tuples(setup):
    data, models = setup
    buf = imagine(data, models, cfg("reverse"), seed=3)
    assert set(np.unique(buf.extras["direction"])) == {1}
    err, rew_err = true_one_step_errors(buf, linear_step)
    flipped = buf.__class__(buf.next_observations, buf.actions, buf.rewards, buf.observations, buf.terminals)
    err_flipped, _ = true_one_step_errors(flipped, linear_step)
    assert err.mean() < 0.1 and err.mean() < 0.25 * err_flipped.mean()
    assert rew_err.mean() < 0.3  # sampled rewards: same level as the forward model here
    # Step 1 ends at real next states of the dataset; later steps end where the last began.
    first = buf.take(buf.extras["step"] == 1)
    real = {tuple(r) for r in data.next_observations.round(6)}
    assert all(tuple(r) in real for r in first.next_observations.round(6))
    second = buf.take(buf.extras["step"] == 2)
    np.testing.assert_allclose(np.sort(second.next_observations, 0), np.sort(first.observations, 0))


def test_forward_only_and_done_flags(setup):
    data, models = setup
    buf = imagine(
        data, ImaginationModels(models.forward_model, None, models.forward_policy, None), cfg("forward"), seed=0
    )
    assert len(buf) == 3 * 500
    assert set(np.unique(buf.extras["direction"])) == {0}
    assert (buf.terminals == 0).all()
    assert np.isnan(buf.extras["deviation"]).all()  # no backward model: no check possible
    step1 = buf.take(buf.extras["step"] == 1)
    real = {tuple(r) for r in data.observations.round(6)}
    assert all(tuple(r) in real for r in step1.observations.round(6))


def test_ev_keeps_the_lowest_variance(setup):
    data, models = setup
    # A tiny reward penalty makes the unfiltered run compute the same variances, same RNG.
    everything = imagine(data, models, cfg("bomi", reward_penalty=1e-12), seed=4)
    kept = imagine(data, models, cfg("ev20"), seed=4)
    ga, gk = groups(everything), groups(kept)
    for key, rows in ga.items():
        np.testing.assert_allclose(
            np.sort(kept.extras["variance"][gk[key]]), np.sort(everything.extras["variance"][rows])[:100]
        )


def test_reward_penalty_subtracts_disagreement(setup):
    data, models = setup
    plain = imagine(data, models, cfg("bomi", reward_penalty=1e-12), seed=5)
    penalised = imagine(data, models, cfg("bomi", reward_penalty=3.0), seed=5)
    diff = plain.rewards - penalised.rewards
    assert (diff >= 0).all() and diff.mean() > 0
    np.testing.assert_allclose(plain.next_observations, penalised.next_observations)


def _constant_ensemble(deltas: list[list[float]], reward: float = 0.5) -> DynamicsModel:
    """A backward-free ensemble whose member m predicts anchor + deltas[m] and ``reward`` with a
    negligible std, whatever its input (zero hidden weights, the head's bias holds the output)."""
    members, obs_dim = len(deltas), len(deltas[0])
    cfg = DynamicsConfig(ensemble_size=members, num_elites=members, hidden_layers=1, hidden_units=4)
    net = GaussianEnsemble(obs_dim + 1, obs_dim + 1, cfg)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.max_logstd.fill_(-20.0)
        net.min_logstd.fill_(-30.0)
        for m, delta in enumerate(deltas):
            net.head.bias[m, 0, : obs_dim + 1] = torch.tensor([*delta, reward])
            net.head.bias[m, 0, obs_dim + 1 :] = -25.0
    return DynamicsModel("forward", obs_dim, 1, cfg, net.eval(), list(range(members)))


def test_reward_penalty_on_a_hand_computed_case():
    """Two members whose mean next states sit at anchor + (0, 0) and anchor + (2, 0): their average
    is 1 away from each, so u = 1 and every reward is 0.5 - 3.0 * 1; with means at + (0, 0) and
    + (0, 4), u = 2. The aleatoric u is the largest norm of a member's std (over state and reward)."""
    states = torch.tensor([[[0.0, 0.0], [5.0, 5.0]], [[2.0, 0.0], [5.0, 9.0]]])  # (members, rows, obs)
    assert penalty_uncertainty(states, torch.zeros(2, 2, 3), "disagreement").tolist() == [1.0, 2.0]
    logstd = torch.log(torch.tensor([[[3.0, 4.0, 0.0], [1.0, 1.0, 1.0]], [[0.0, 0.0, 1.0], [2.0, 2.0, 1.0]]]))
    assert penalty_uncertainty(states, logstd, "aleatoric").tolist() == pytest.approx([5.0, 3.0])

    data = Transitions(
        np.zeros((50, 2), np.float32), np.zeros((50, 1), np.float32), np.zeros(50), np.zeros((50, 2)), np.zeros(50)
    )
    pol_cfg = CVAEConfig(hidden_units=8, max_steps=1)
    policy, _ = fit_rollout_policy(data, "forward", 1.0, pol_cfg, seed=0)
    models = ImaginationModels(forward_model=_constant_ensemble([[0.0, 0.0], [2.0, 0.0]]), forward_policy=policy)
    out = imagine(data, models, cfg("forward", rollout_batch=40, forward_horizon=1), seed=0)
    np.testing.assert_allclose(out.rewards, 0.5 - 3.0 * 1.0, atol=1e-5)
    plain = imagine(data, models, cfg("forward", rollout_batch=40, forward_horizon=1, reward_penalty=0.0), seed=0)
    np.testing.assert_allclose(plain.rewards, 0.5, atol=1e-5)
    np.testing.assert_allclose(plain.next_observations, out.next_observations)


def test_fifo_capacity_and_skipped_rounds(setup):
    data, models = setup
    c = cfg("cabi", keep_percent=20, rounds=50, capacity=1000, forward_horizon=1, backward_horizon=1)
    assert c.yield_per_round() == 200 and c.effective_rounds() == 5
    buf = imagine(data, models, c, seed=0)
    assert len(buf) == 1000
    no_skip = c.model_copy(update={"rounds": 7, "skip_discarded_rounds": False})
    buf = imagine(data, models, no_skip, seed=0)
    assert len(buf) == 1000 and buf.extras["round"].min() == 2  # oldest two rounds pushed out
    paper = ImaginationConfig()
    assert paper.yield_per_round() == 72_000 and paper.effective_rounds() == 28


def test_k_zero_gives_an_empty_buffer(setup):
    data, models = setup
    assert len(imagine(data, models, cfg("cabi", keep_percent=0), seed=0)) == 0


def test_bad_settings_are_refused(setup):
    data, models = setup
    with pytest.raises(ValueError, match="keeps every sample"):
        ImaginationConfig(method="bomi", keep_percent=20)
    with pytest.raises(ValueError, match="unknown imagination method"):
        parse_method("sideways")
    with pytest.raises(ValueError, match="fixes k"):
        parse_method("ev20", 30)
    with pytest.raises(ValueError):
        ImaginationConfig(keep_percent=120)
    with pytest.raises(ValueError, match="needs"):
        imagine(data, ImaginationModels(models.forward_model, None, models.forward_policy, None), cfg("cabi"))


def test_dataset_prediction_errors_price_planted_errors_and_the_check_removes_them(setup):
    from cabi_core.reporting.metrics import dataset_prediction_errors

    data, models = setup
    clean = dataset_prediction_errors(data, models.forward_model, models.backward_model, seed=4)
    spoiled = copy.deepcopy(models.forward_model)
    bad = spoiled.elites[1:]
    with torch.no_grad():
        for m in bad:  # 0.3 off in 3 state dims: +3 * 0.09 squared error on their rows
            spoiled.network.head.bias[m, 0, :3] += 0.3
    planted = dataset_prediction_errors(data, spoiled, models.backward_model, seed=4)
    assert (clean["rows"], clean["admitted"]) == (3000, 600)
    assert planted["fwd_model"] - clean["fwd_model"] == pytest.approx(2 / 3 * 0.27, abs=0.02)
    assert planted["fwd_admitted"] < 0.2 * planted["fwd_model"]
    assert clean["fwd_admitted"] <= clean["fwd_model"] and clean["bwd_admitted"] <= clean["bwd_model"]
    # the backward predictions are drawn the same way; only their check used the spoiled model
    assert planted["bwd_model"] == clean["bwd_model"]


def test_the_method_rule_parses_labels_and_says_which_take_k():
    assert split_method(" EV20 ") == ("ev", 20.0) and split_method("cabi") == ("cabi", None)
    assert parse_method("ev12.5") == {"method": "ev", "keep_percent": 12.5}
    assert parse_method("cabi", 30) == {"method": "cabi", "keep_percent": 30}
    assert [takes_k(m) for m in ("cabi", "ev", "ev20", "bomi", "forward", "reverse")] == [
        True,
        True,
        False,
        False,
        False,
        False,
    ]
    assert names_own_k("ev20") and not names_own_k("ev")
    assert method_label("ev", 20.0) == "ev20" and method_label("ev5") == "ev5" and method_label("cabi", 20.0) == "cabi"
    assert ImaginationConfig(**parse_method("ev20")).label == "ev20"
    assert ImaginationConfig(method="bomi").label == "bomi"


def test_configs_that_differ_in_what_they_keep_share_one_rollout(setup):
    data, models = setup
    amounts = {"rounds": 50, "capacity": 1500, "forward_horizon": 1, "backward_horizon": 2}
    configs = [
        cfg("cabi", keep_percent=10, **amounts),
        cfg("cabi", keep_percent=20, **amounts),
        cfg("cabi", keep_percent=50, **{**amounts, "capacity": 4000}),
        cfg("bomi", **amounts),
        cfg("ev30", **amounts),
        cfg("cabi", keep_percent=0, **amounts),
    ]
    assert len({c.effective_rounds() for c in configs}) == 6  # every config takes its own number of rounds
    rounds = []

    together = imagine_together(data, models, configs, seed=11, progress=lambda r, total: rounds.append(total))
    assert set(rounds) == {max(c.effective_rounds() for c in configs)}
    for config, buffer in zip(configs, together, strict=True):
        alone = imagine(data, models, config, seed=11)
        assert len(buffer) == len(alone) == min(config.capacity, config.effective_rounds() * config.yield_per_round())
        for name in ("observations", "actions", "rewards", "next_observations", "terminals"):
            np.testing.assert_array_equal(getattr(buffer, name), getattr(alone, name))
        for name, values in alone.extras.items():
            np.testing.assert_array_equal(buffer.extras[name], values)
    assert not shares_rollouts(configs[0], cfg("forward", **amounts))
    assert not shares_rollouts(configs[0], cfg("cabi", keep_percent=10, **{**amounts, "forward_horizon": 2}))
    with pytest.raises(ValueError, match="does not share"):
        imagine_together(data, models, [configs[0], cfg("cabi", **{**amounts, "rollout_batch": 400})])
