"""Measurements of imagined data: errors against a true simulator, and RiskWorld region shares."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from cabi_core.envs import riskworld
from cabi_core.imagination import double_check_deviation, keep_smallest
from cabi_core.models.dynamics import DynamicsModel
from cabi_core.transitions import Transitions

StepFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def true_one_step_errors(buffer: Transitions, step: StepFn) -> tuple[np.ndarray, np.ndarray]:
    """Per transition: ||s' - f(s, a)||_2 and |r - r(s, a)| against a true one-step function.

    Backward-generated tuples are checked the same way, in forward time: the real simulator is
    stepped from the imagined s with the sampled a and compared with the s' they lead to.
    """
    true_next, true_reward, _ = step(buffer.observations, buffer.actions)
    state_err = np.linalg.norm(buffer.next_observations - true_next, axis=-1)
    reward_err = np.abs(buffer.rewards - true_reward)
    return state_err, reward_err


def dataset_prediction_errors(
    data: Transitions,
    forward_model: DynamicsModel,
    backward_model: DynamicsModel,
    keep_percent: float = 20.0,
    seed: int = 0,
) -> dict[str, float]:
    """Table 8 as the appendix defines it: one-step prediction error against the dataset.

    For each real (s, a, r, s'): the forward model's sample (ŝ', r̂) from (s, a), with
    ε_fwd = ‖s' − ŝ'‖² + (r − r̂)²; the backward model's (ŝ, r̂) from (s', a), with
    ε_bwd = ‖s − ŝ‖² + (r − r̂)². Each prediction is a Gaussian sample of one uniformly drawn
    elite, as the rollouts draw them. ``*_model`` is the mean over every row (the model alone,
    the paper's "unidirectional" column); ``*_admitted`` over the ``keep_percent`` % of rows
    the double check admits (the other direction's model reconstructs the anchor with the same
    elite position, and the rows with the smallest deviation are kept), the paper's CABI column.
    """
    gen = torch.Generator().manual_seed(seed)
    obs, nxt = torch.as_tensor(data.observations), torch.as_tensor(data.next_observations)
    act, rew = torch.as_tensor(data.actions), torch.as_tensor(data.rewards)
    keep = int(round(len(data) * keep_percent / 100.0))  # noqa: RUF046 - a NumPy keep_percent rounds to a float on NumPy 1.x
    out: dict[str, float] = {"rows": float(len(data)), "admitted": float(keep)}
    for label, model, checker, anchor, target in (
        ("fwd", forward_model, backward_model, obs, nxt),
        ("bwd", backward_model, forward_model, nxt, obs),
    ):
        elite_pos = torch.randint(model.num_elites, (len(data),), generator=gen)
        predicted, reward = model.sample(anchor, act, elite_pos, gen)
        error = ((target - predicted) ** 2).sum(-1) + (rew - reward) ** 2
        deviation = double_check_deviation(checker, anchor, predicted, act, elite_pos, gen)
        admitted = keep_smallest(deviation, keep, len(data))
        out[f"{label}_model"] = float(error.mean())
        out[f"{label}_admitted"] = float(error[admitted].mean()) if len(admitted) else float("nan")
    return out


def generated_states(buffer: Transitions) -> np.ndarray:
    """The state each imagined tuple invented: s' for forward steps, s for backward ones."""
    direction = buffer.extras.get("direction")
    if direction is None:
        return buffer.next_observations
    backward = (np.asarray(direction) == 1)[:, None]
    return np.where(backward, buffer.observations, buffer.next_observations)


def riskworld_stats(buffer: Transitions, config: riskworld.RiskWorldConfig | None = None) -> dict[str, float]:
    """The RiskWorld table's row for one buffer.

    ``danger_share`` / ``outside_share`` are over next states s' (where each imagined step lands);
    ``gen_*`` repeat them over the states the models invented (s' forward, s backward).
    """
    n = len(buffer)
    if n == 0:
        nan = float("nan")
        return {
            "samples": 0,
            "danger_share": nan,
            "outside_share": nan,
            "true_state_error": nan,
            "true_reward_error": nan,
            "gen_danger_share": nan,
            "gen_outside_share": nan,
        }
    state_err, reward_err = true_one_step_errors(buffer, lambda s, a: riskworld.true_step(s, a, config))
    nxt, gen = buffer.next_observations, generated_states(buffer)
    return {
        "samples": n,
        "danger_share": float(riskworld.in_danger(nxt).mean()),
        "outside_share": float((~riskworld.inside_domain(nxt)).mean()),
        "true_state_error": float(state_err.mean()),
        "true_reward_error": float(reward_err.mean()),
        "gen_danger_share": float(riskworld.in_danger(gen).mean()),
        "gen_outside_share": float((~riskworld.inside_domain(gen)).mean()),
    }
