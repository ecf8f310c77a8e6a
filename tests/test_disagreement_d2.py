"""Table 9 by the appendix's Definition D.2: ε_i = mean over the kept samples of step i of
‖s − s̃‖² (summed over state dimensions) + (r − r̃)², with the start row's recorded r at step 1;
checked by hand on stub models, against the imagination's own draws, and through a small store."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
import pandas as pd
import pytest
import torch

from cabi_core.imagination import ImaginationConfig, ImaginationModels, imagine
from cabi_core.models.cvae import ConditionalVAE, CVAEConfig, RolloutPolicy
from cabi_core.models.dynamics import DynamicsConfig, DynamicsModel, GaussianEnsemble
from cabi_core.reporting import paper_results
from cabi_core.reporting.beside_paper import disagreement_beside_paper
from cabi_core.reporting.metrics import bidirectional_disagreement, d2_terms
from cabi_core.reporting.tables import disagreement_d2_stats, disagreement_table, imagined_stats
from cabi_core.storage import store
from cabi_core.transitions import Transitions
from tests.helpers import linear_gaussian

# --- hand-computed: stub models with known outputs -------------------------------------------


class ShiftModel:
    """A deterministic one-elite 'ensemble': other = anchor + shift + error(a) in every state
    dimension, error 0.5 for a > 0 and 1.0 otherwise (when ``errs``), and a constant reward."""

    elites: ClassVar[list[int]] = [0]
    num_elites = 1
    device = torch.device("cpu")

    def __init__(self, shift: float, reward: float, errs: bool) -> None:
        self.shift, self.reward, self.errs = shift, reward, errs

    def sample(self, anchor, actions, elite_pos, generator=None):
        error = torch.where(actions > 0, 0.5, 1.0) if self.errs else torch.zeros_like(actions)
        return anchor + self.shift + error, torch.full((len(anchor),), self.reward)


class AlternatingPolicy:
    """a = +1 on even rows of the batch, −1 on odd ones: half the samples of every step each."""

    def sample(self, states, generator=None):
        return torch.where(torch.arange(len(states)) % 2 == 0, 1.0, -1.0)[:, None]


def stub_models() -> ImaginationModels:
    """Forward: s' = s + 1, r̂ = 2. Backward: s = s' − 1 + e(a), r̂ = 1. So either direction's
    check reconstructs its anchor off by e(a) in both state dimensions: ‖s − s̃‖² = 2·e²,
    0.5 for a = +1 and 2.0 for a = −1; the checking model's reward r̃ is 1 going forward and
    2 going backward."""
    policy = AlternatingPolicy()
    return ImaginationModels(ShiftModel(1.0, 2.0, False), ShiftModel(-1.0, 1.0, True), policy, policy)  # type: ignore[arg-type]


STUB_DATA = Transitions(
    observations=[[0.0, 1.0], [2.0, -1.0], [0.5, 0.5]],
    actions=[[0.0], [0.0], [0.0]],
    rewards=[4.0, 4.0, 4.0],
    next_observations=[[1.0, 1.0], [0.0, 3.0], [-2.0, 0.5]],
    terminals=[0.0, 0.0, 0.0],
)


def by_column(rows: list[dict], value: str = "d2") -> dict[str, float]:
    return {f"{r['direction'][0]}{r['step']}": r[value] for r in rows}


def stub_config(method: str) -> ImaginationConfig:
    k = {"keep_percent": 50.0} if method == "cabi" else {}
    return ImaginationConfig(method=method, rollout_batch=4, forward_horizon=3, backward_horizon=3, **k)


def test_d2_terms_sum_the_state_gap_over_dimensions_and_square_the_reward_gap():
    state, reward = d2_terms(
        torch.tensor([[0.0, 0.0], [1.0, 2.0]]),
        torch.tensor([[1.0, 2.0], [1.0, 0.0]]),
        torch.tensor([3.0, 0.0]),
        torch.tensor([1.0, 1.0]),
    )
    assert state.tolist() == [5.0, 4.0]  # 1 + 4, 0 + 4: summed, not averaged
    assert reward.tolist() == [4.0, 1.0]


def test_cabi_d2_by_hand_keeps_the_half_with_the_smaller_gap():
    """k = 50 keeps the a = +1 half (state term 0.5). Step 1: forward (4 − r̃ = 1)² = 9,
    backward (4 − 2)² = 4 against the recorded r = 4; later steps (r̂ − r̃)² = 1 both ways."""
    rows = bidirectional_disagreement(STUB_DATA, stub_models(), stub_config("cabi"))
    assert by_column(rows) == pytest.approx({"f1": 9.5, "f2": 1.5, "f3": 1.5, "b1": 4.5, "b2": 1.5, "b3": 1.5})
    assert by_column(rows, "samples") == dict.fromkeys(("f1", "f2", "f3", "b1", "b2", "b3"), 2)
    assert by_column(rows, "state") == pytest.approx(dict.fromkeys(("f1", "f2", "f3", "b1", "b2", "b3"), 0.5))
    assert by_column(rows, "mean_dim") == pytest.approx(dict.fromkeys(("f1", "f2", "f3", "b1", "b2", "b3"), 0.25))


def test_bomi_d2_by_hand_averages_every_sample():
    """Both halves: state term (0.5 + 2.0) / 2 = 1.25, mean-over-dimensions (0.25 + 1) / 2."""
    rows = bidirectional_disagreement(STUB_DATA, stub_models(), stub_config("bomi"))
    assert by_column(rows) == pytest.approx({"f1": 10.25, "f2": 2.25, "f3": 2.25, "b1": 5.25, "b2": 2.25, "b3": 2.25})
    assert by_column(rows, "samples") == dict.fromkeys(("f1", "f2", "f3", "b1", "b2", "b3"), 4)
    assert by_column(rows, "mean_dim") == pytest.approx(dict.fromkeys(("f1", "f2", "f3", "b1", "b2", "b3"), 0.625))


def test_model_reward_at_step_one_drops_the_recorded_reward():
    """step1_reward='model': (r̂ − r̃)² = 1 at step 1 too, in both directions."""
    rows = bidirectional_disagreement(STUB_DATA, stub_models(), stub_config("cabi"), step1_reward="model")
    assert by_column(rows) == pytest.approx(dict.fromkeys(("f1", "f2", "f3", "b1", "b2", "b3"), 1.5))


def test_methods_without_a_double_check_are_refused():
    with pytest.raises(ValueError, match=r"D\.2"):
        bidirectional_disagreement(STUB_DATA, stub_models(), ImaginationConfig(method="ev", rollout_batch=4))


# --- real (untrained) models: the imagination's own draws ---------------------------------


def tiny_models(obs_dim: int, act_dim: int, seed: int = 0) -> ImaginationModels:
    """Randomly initialised small ensembles (3 members, elites 0 and 2) and CVAEs."""
    torch.manual_seed(seed)
    dyn = DynamicsConfig(ensemble_size=3, num_elites=2, hidden_layers=1, hidden_units=8)
    cvae = CVAEConfig(hidden_units=8, hidden_layers=1)

    def ensemble(direction: str) -> DynamicsModel:
        net = GaussianEnsemble(obs_dim + act_dim, obs_dim + 1, dyn).eval()
        return DynamicsModel(direction, obs_dim, act_dim, dyn, net, [0, 2], [0.1, 0.2, 0.3])  # type: ignore[arg-type]

    def policy(direction: str) -> RolloutPolicy:
        net = ConditionalVAE(obs_dim, act_dim, np.ones(act_dim, np.float32), cvae).eval()
        return RolloutPolicy(direction, cvae, net)  # type: ignore[arg-type]

    return ImaginationModels(ensemble("forward"), ensemble("backward"), policy("forward"), policy("backward"))


DATA = linear_gaussian(60, seed=1)


def imagine_config(method: str, batch: int) -> ImaginationConfig:
    return ImaginationConfig(
        method=method,
        rollout_batch=batch,
        rounds=1,
        forward_horizon=3,
        backward_horizon=2,
        reward_penalty=0.0,
        **({"keep_percent": 20.0} if method == "cabi" else {}),
    )


@pytest.mark.parametrize("method", ["cabi", "bomi"])
def test_d2_rolls_out_with_the_imaginations_draws(method):
    """Same seed and batch as one round of ``imagine``: the same samples are kept per step, so
    the mean-over-dimensions deviation matches the buffer's stored one."""
    models, config = tiny_models(DATA.obs_dim, DATA.act_dim), imagine_config(method, 200)
    buffer = imagine(DATA, models, config, seed=7)
    stored = pd.DataFrame({c: buffer.extras[c] for c in ("direction", "step", "deviation")})
    rows = bidirectional_disagreement(DATA, models, config, seed=7)
    assert len(rows) == 5  # 3 forward steps, 2 backward
    for row in rows:
        part = stored[(stored["direction"] == (row["direction"] == "backward")) & (stored["step"] == row["step"])]
        assert row["samples"] == len(part) == (40 if method == "cabi" else 200)
        assert row["mean_dim"] == pytest.approx(float(part["deviation"].astype(np.float64).mean()), rel=1e-6)
        assert row["d2"] == pytest.approx(row["state"] + row["reward"])
        assert row["state"] == pytest.approx(DATA.obs_dim * row["mean_dim"], rel=1e-5)


# --- through a store: the table builder ----------------------------------------------------


def _commit(root, name: str, arrays: dict[str, np.ndarray], attrs: dict) -> str:
    group = store.begin_group(root, name)
    store.write_arrays(group, arrays)
    return store.commit_stage(group, "test-key", attrs)


def write_cell(task_dir: Path, models: ImaginationModels, methods: tuple[str, ...]) -> None:
    """A data store and a seed-0 cell store holding the six fitted groups and one committed
    imagine group per method, wired by commit tokens as the stages wire them."""
    task_dir.mkdir(parents=True)
    data_root = store.open_root(task_dir / "data.zarr")
    tokens = {
        "data": _commit(data_root, "dataset/d", DATA.arrays(), {"dataset": {"source": "test", "transitions": 60}})
    }
    cell = store.open_root(task_dir / "seed0.zarr")
    for d in ("forward", "backward"):
        model, policy = getattr(models, f"{d}_model"), getattr(models, f"{d}_policy")
        arrays, meta = model.to_arrays()
        tokens[f"dynamics-{d}"] = _commit(cell, f"dynamics-{d}/m", arrays, {"model": meta})
        elites = {"elites": model.elites, "holdout_mse": model.holdout_mse}
        tokens[f"elites-{d}"] = _commit(cell, f"elites-{d}/m", {}, elites)
        arrays, meta = policy.to_arrays()
        tokens[f"cvae-{d}"] = _commit(cell, f"cvae-{d}/m", arrays, {"model": meta})
    for method in methods:
        config = imagine_config(method, 100)
        buffer = imagine(DATA, models, config, seed=3)
        attrs = {"config": config.model_dump(mode="json"), "inputs": tokens, "seed": 3}
        _commit(cell, f"imagine/{method}", buffer.arrays(), attrs)


def test_the_table_builder_measures_the_stores_models(tmp_path):
    """disagreement_d2_stats loads the committed models and gives what the function gives on
    them; Table 9 shows D.2 in f1…/b1…, beside the paper's, with the buffers' old
    mean-over-dimensions deviation kept in *_mean_dim."""
    models = tiny_models(DATA.obs_dim, DATA.act_dim, seed=4)
    write_cell(tmp_path / "door-human", models, ("cabi", "bomi"))

    stats = disagreement_d2_stats(tmp_path, batch=64, seed=5)
    assert sorted(stats["method"].unique()) == ["bomi", "cabi"]
    table = disagreement_table(tmp_path, batch=64, seed=5)
    steps = ["b1", "b2", "f1", "f2", "f3"]
    assert list(table.columns) == [*steps, *(f"{c}_mean_dim" for c in steps)]
    for method in ("cabi", "bomi"):
        config = imagine_config(method, 64)  # the table builder takes neither its rounds nor its reward penalty
        expected = by_column(bidirectional_disagreement(DATA, models, config, seed=5))
        got = stats[stats["method"] == method]
        assert dict(zip(got["direction"].str[0] + got["step"].astype(str), got["d2"], strict=True)) == pytest.approx(
            expected
        )
        assert table.loc[("door-human", method), steps].to_dict() == pytest.approx(expected)
    old = imagined_stats(tmp_path)
    old_cabi_b2 = old[(old["method"] == "cabi") & (old["direction"] == "backward") & (old["step"] == 2)]
    assert table.loc[("door-human", "cabi"), "b2_mean_dim"] == pytest.approx(old_cabi_b2["disagreement"].item())

    beside = disagreement_beside_paper(table)
    assert list(beside.columns[:5]) == steps and "paper f1" in beside.columns and "f1_mean_dim" in beside.columns
    assert "paper f1_mean_dim" not in beside.columns
    assert beside.loc[("door-human", "bomi"), "paper f1"] == paper_results.DISAGREEMENT[("door-human", "bomi")]["f1"]
