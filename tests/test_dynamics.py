"""The probabilistic ensemble: fits a known system, keeps honest snapshots, picks true elites."""

import copy

import numpy as np
import pytest
import torch

from cabi_core.models.dynamics import (
    DynamicsConfig,
    DynamicsModel,
    GaussianEnsemble,
    fit_dynamics,
    holdout_size,
    reselect_elites,
    split_holdout,
)
from tests.helpers import linear_gaussian, linear_step

SMALL = DynamicsConfig(ensemble_size=5, num_elites=3, hidden_layers=2, hidden_units=64, epochs=40)


@pytest.fixture(scope="module")
def fitted():
    data = linear_gaussian(4000, noise=0.05, seed=0)
    model, report = fit_dynamics(data, "forward", SMALL, seed=3)
    return data, model, report


def test_holdout_size_rule():
    cfg = DynamicsConfig()
    assert holdout_size(100, cfg) == 21  # 20 % + 1
    assert holdout_size(1_000_000, cfg) == 1000  # capped
    assert holdout_size(3, cfg) == 1


def test_recovers_mean_and_noise_level_of_linear_gaussian(fitted):
    _, model, _ = fitted
    test = linear_gaussian(2000, noise=0.05, seed=99)
    s, a = torch.as_tensor(test.observations), torch.as_tensor(test.actions)
    true_next, true_r, _ = linear_step(test.observations, test.actions)
    for member in model.elites:
        with torch.no_grad():
            mean, logstd = model.network.forward_member(torch.cat([s, a], -1), member)
        pred_next = s + mean[:, :3]
        mean_err = ((pred_next.numpy() - true_next) ** 2).mean()
        assert mean_err < 0.05**2 * 0.5, f"member {member} mean error {mean_err}"  # well under noise
        state_std = logstd[:, :3].exp().mean().item()
        assert 0.035 < state_std < 0.07, f"member {member} std {state_std} vs true 0.05"
        # The reward is deterministic: its std must be far below the state noise.
        assert logstd[:, 3].exp().mean().item() < 0.03
        assert np.abs(mean[:, 3].numpy() - true_r).mean() < 0.05


def test_samples_carry_the_noise(fitted):
    _, model, _ = fitted
    test = linear_gaussian(3000, noise=0.05, seed=5)
    s, a = torch.as_tensor(test.observations), torch.as_tensor(test.actions)
    pos = torch.zeros(len(s), dtype=torch.long)
    gen = torch.Generator().manual_seed(0)
    sampled, _ = model.sample(s, a, pos, gen)
    true_next, _, _ = linear_step(test.observations, test.actions)
    resid = sampled.numpy() - true_next
    assert 0.04 < resid.std() < 0.065


def test_snapshots_and_elites_are_the_true_holdout_best(fitted):
    data, model, report = fitted
    _, hold = split_holdout(data, SMALL, seed=3)
    assert len(hold) == report.holdout_samples == holdout_size(len(data), SMALL)
    errors = model.holdout_errors(hold)
    # Each kept snapshot is the member's best epoch: its error equals the recorded best ...
    np.testing.assert_allclose(errors, report.best_holdout_mse, rtol=1e-5)
    for m in range(SMALL.ensemble_size):
        assert report.best_holdout_mse[m] == pytest.approx(min(ep[m] for ep in report.holdout_mse))
    # ... and the elites are exactly the members best on the hold-out.
    assert model.elites == list(np.argsort(errors)[: SMALL.num_elites])


def test_planted_bad_members_are_not_elites(fitted):
    data, model, _ = fitted
    _, hold = split_holdout(data, SMALL, seed=3)
    spoiled = DynamicsModel(**{**model.__dict__, "network": copy.deepcopy(model.network)})
    bad = model.elites[:2]
    with torch.no_grad():
        for m in bad:
            spoiled.network.head.bias[m] += 0.5  # every prediction of these members is off
    reranked = reselect_elites(spoiled, hold)
    assert not set(bad) & set(reranked.elites)
    assert len(reranked.elites) == SMALL.num_elites


def test_backward_model_predicts_previous_state():
    data = linear_gaussian(4000, noise=0.02, seed=1)
    model, _ = fit_dynamics(data, "backward", SMALL.model_copy(update={"epochs": 25}), seed=0)
    test = linear_gaussian(1000, noise=0.02, seed=7)
    nxt, a = torch.as_tensor(test.next_observations), torch.as_tensor(test.actions)
    pred_prev, pred_r = model.sample(nxt, a, torch.zeros(len(nxt), dtype=torch.long), deterministic=True)
    assert ((pred_prev.numpy() - test.observations) ** 2).mean() < 0.01
    assert np.abs(pred_r.numpy() - test.rewards).mean() < 0.1


def test_batched_forward_equals_per_member():
    cfg = DynamicsConfig(ensemble_size=3, num_elites=2, hidden_layers=2, hidden_units=16)
    net = GaussianEnsemble(5, 4, cfg)
    x = torch.randn(3, 10, 5)
    mean, logstd = net(x)
    for m in range(3):
        m_mean, m_logstd = net.forward_member(x[m], m)
        torch.testing.assert_close(mean[m], m_mean)
        torch.testing.assert_close(logstd[m], m_logstd)
    assert (logstd <= net.max_logstd + 1e-6).all() and (logstd >= net.min_logstd - 1e-6).all()


def test_round_trip_through_arrays(fitted):
    _, model, _ = fitted
    arrays, meta = model.to_arrays()
    again = DynamicsModel.from_arrays(arrays, meta)
    x = torch.randn(7, 3), torch.randn(7, 2)
    pos = torch.tensor([0, 1, 2, 0, 1, 2, 0])
    torch.testing.assert_close(model.sample(*x, pos, deterministic=True), again.sample(*x, pos, deterministic=True))


def test_config_validation():
    with pytest.raises(ValueError, match="num_elites"):
        DynamicsConfig(ensemble_size=3, num_elites=5)
    with pytest.raises(ValueError, match="at least 2"):
        fit_dynamics(linear_gaussian(1), "forward", SMALL)


def test_fused_adam_is_the_plain_update_up_to_rounding():
    """The fused optimiser (the default, for speed) fits what the one-tensor-at-a-time Adam fits:
    same data, seed and config, weights and hold-out errors equal to float rounding."""
    data = linear_gaussian(1500, noise=0.05, seed=1)
    cfg = SMALL.model_copy(update={"epochs": 3, "precision": "fp32"})
    plain, plain_report = fit_dynamics(data, "forward", cfg.model_copy(update={"fused_adam": False}), seed=0)
    fused, fused_report = fit_dynamics(data, "forward", cfg, seed=0)
    assert cfg.fused_adam
    for a, b in zip(plain.network.state_dict().values(), fused.network.state_dict().values(), strict=False):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(plain_report.best_holdout_mse, fused_report.best_holdout_mse, rtol=1e-3)
    assert plain_report.elites == fused_report.elites


def test_loss_is_the_authors_mean_on_a_hand_computed_case():
    from cabi_core.models.dynamics import ensemble_loss

    cfg = DynamicsConfig(ensemble_size=2, num_elites=1, hidden_layers=1, hidden_units=4)
    net = GaussianEnsemble(3, 2, cfg)  # log-std bounds at their init: max +1, min -5 per dim
    mean = torch.zeros(2, 1, 2)
    target = torch.tensor([[[1.0, 2.0]], [[1.0, 2.0]]])
    logstd = torch.stack([torch.zeros(1, 2), torch.full((1, 2), np.log(2.0))])
    # member 0: 0.5*1 + 0, 0.5*4 + 0; member 1: 0.5*1/4 + ln 2, 0.5*4/4 + ln 2
    terms = [0.5, 2.0, 0.125 + np.log(2.0), 0.5 + np.log(2.0)]
    bound = 0.01 * (1.0 - (-5.0))
    loss, nll = (t.detach() for t in ensemble_loss(net, mean, logstd, target, cfg))
    assert float(nll) == pytest.approx(sum(terms) / 4, abs=1e-6)
    assert float(loss) == pytest.approx(sum(terms) / 4 + bound, abs=1e-6)
    summed = cfg.model_copy(update={"loss_form": "summed"})
    loss, nll = (t.detach() for t in ensemble_loss(net, mean, logstd, target, summed))
    assert float(nll) == pytest.approx(sum(terms), abs=1e-6)  # rows 1: members' dim-sums added
    assert float(loss) == pytest.approx(sum(terms) + bound, abs=1e-6)


def test_authors_form_decays_every_parameter_and_summed_only_weights():
    from cabi_core.models.dynamics import _make_optimiser

    cfg = DynamicsConfig(ensemble_size=2, num_elites=1, hidden_layers=1, hidden_units=4)
    net = GaussianEnsemble(3, 2, cfg)
    (group,) = _make_optimiser(net, cfg).param_groups
    assert group["weight_decay"] == 7.5e-5 and len(group["params"]) == len(list(net.parameters()))
    groups = _make_optimiser(net, cfg.model_copy(update={"loss_form": "summed"})).param_groups
    decayed = [g for g in groups if g["weight_decay"] > 0]
    assert len(decayed) == 1 and {id(p) for p in decayed[0]["params"]} == {id(p) for p in net.weight_parameters()}
