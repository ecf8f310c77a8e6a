"""Imagination: forward and backward model rollouts and the filters that decide what is kept.

Every method of the paper's comparison runs through ``imagine``; they differ only in which
directions roll out and which score ranks the samples of each rollout step:

| method    | directions         | kept per step                                            |
|-----------|--------------------|----------------------------------------------------------|
| forward   | forward            | all                                                      |
| reverse   | backward           | all (ROMI-like)                                          |
| bomi      | forward + backward | all (CABI with k = 100)                                  |
| cabi      | forward + backward | the k % with the smallest double-check deviation         |
| ev        | forward + backward | the k % with the smallest ensemble variance (EV-k)       |

Double check (forward step): a ~ pi_f(s); elite i drawn per sample; (s', r) ~ p_fwd,i(s, a);
s~ ~ p_bwd,i(s', a) with the *same elite position* i; deviation = mean_d (s - s~)^2. Backward
steps mirror it. Rollouts continue from all next states, rejected ones included; every imagined
transition has done = 0, and backward rollouts are stored as ordinary forward-time tuples
(s, a, r, s').

Reward penalty (the authors' code; the appendix does not mention it): every imagined reward
becomes r - lambda * u before the double check, with u the generating ensemble's uncertainty at
(anchor, a) over its elites, ``disagreement`` (the default: the largest distance of an elite's
mean state from the elites' average) or ``aleatoric`` (the largest norm of an elite's predicted
std); lambda = ``reward_penalty`` (3.0, as the authors' code; 0 turns it off).

EV-k ranks by the variance, across the generating ensemble's elites, of their mean predicted
state, averaged over state dimensions: the forward ensemble for forward steps, the backward one
for backward steps.

Amounts follow the authors' code: ``rounds`` rounds of ``rollout_batch`` start states per
direction into a FIFO buffer of the newest ``capacity`` samples. Rounds are independent (each
draws fresh start states from the real data), so rounds whose every sample the FIFO would push
out are skipped (``skip_discarded_rounds``): the kept buffer has the same distribution at a
fraction of the cost.

The filter draws no random number and rounds are drawn in order, so configs that differ only in
their filter (a k sweep; CABI beside BOMI and EV-k) roll out the very same samples: round r of a
k = 20 run is round r of a k = 10 run. ``imagine_together`` rolls out once, for the config whose
FIFO keeps the most rounds, and gives each config the buffer ``imagine`` would make of it alone.

The rollouts run where the models are (their device); every random number (start states, elite
choices, model and policy noise) is drawn from the one CPU generator and moved there, so a seed
rolls out from the same draws on every device.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cabi_core.methods import DEFAULT_KEEP_PERCENT, KEEP_ALL_METHODS, Method, method_label
from cabi_core.models.cvae import RolloutPolicy
from cabi_core.models.dynamics import DynamicsModel
from cabi_core.transitions import Transitions

DIRECTION_CODES = {"forward": 0, "backward": 1}


class ImaginationConfig(BaseModel):
    """Rollout amounts and the filter; defaults are the authors' code."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    method: Method = "cabi"
    keep_percent: float = Field(DEFAULT_KEEP_PERCENT, ge=0, le=100, description="k: share kept per step (cabi, ev)")
    forward_horizon: int = Field(3, ge=1)
    backward_horizon: int = Field(3, ge=1)
    rollout_batch: int = Field(60_000, ge=1, description="start states per direction per round")
    rounds: int = Field(200, ge=1)
    capacity: int = Field(2_000_000, ge=1, description="FIFO model buffer: newest samples kept")
    reward_penalty: float = Field(
        3.0,
        ge=0,
        description="every imagined reward becomes r - reward_penalty * u (the authors' code: 3.0; "
        "the appendix does not mention it; 0 turns it off)",
    )
    uncertainty: Literal["disagreement", "aleatoric"] = Field(
        "disagreement",
        description="u of the reward penalty, over the generating ensemble's elites: disagreement = "
        "max over elites of the distance of its mean next state from the elites' average mean (the "
        "authors' default); aleatoric = max over elites of the norm of its predicted std over state and reward",
    )
    skip_discarded_rounds: bool = True

    @model_validator(mode="before")
    @classmethod
    def _method_default_k(cls, values: dict) -> dict:
        """k defaults to 20 for the filtered methods; the unfiltered ones keep everything."""
        if not isinstance(values, dict):
            return values
        values = dict(values)
        method = values.get("method", "cabi")
        k = values.get("keep_percent")
        if method in KEEP_ALL_METHODS:
            if k is not None and float(k) != 100.0:
                raise ValueError(f"method {method!r} keeps every sample (k = 100); got keep_percent={k}")
            values["keep_percent"] = 100.0
        elif k is None:
            values["keep_percent"] = DEFAULT_KEEP_PERCENT
        return values

    @property
    def label(self) -> str:
        """The method as cells, tables and figures name it (``ev20`` for EV with k = 20)."""
        return method_label(self.method, self.keep_percent)

    @property
    def filter_name(self) -> str:
        """The filter in words, k included (the label leaves CABI's k to a column of its own):
        ``cabi k=20``, ``ev20``, ``bomi``."""
        return f"cabi k={self.keep_percent:g}" if self.method == "cabi" else self.label

    @property
    def directions(self) -> tuple[str, ...]:
        return {"forward": ("forward",), "reverse": ("backward",)}.get(self.method, ("forward", "backward"))

    @property
    def model_directions(self) -> tuple[str, ...]:
        """Directions a cell fits a dynamics ensemble and a CVAE for: the rollout directions,
        and both for CABI's double check."""
        if self.method == "cabi":
            return ("forward", "backward")
        return self.directions

    def kept_per_step(self) -> int:
        """Samples kept per rollout step: ``int(k/100 · N)``, floored as the authors' code takes its
        top-k count (``int(top_k * N)``)."""
        return int(self.keep_percent / 100.0 * self.rollout_batch)

    def yield_per_round(self) -> int:
        horizons = {"forward": self.forward_horizon, "backward": self.backward_horizon}
        return sum(horizons[d] for d in self.directions) * self.kept_per_step()

    def effective_rounds(self) -> int:
        """Rounds actually run: all of them, or only those whose output the FIFO keeps."""
        per_round = self.yield_per_round()
        if per_round == 0:
            return 0
        if not self.skip_discarded_rounds:
            return self.rounds
        return min(self.rounds, math.ceil(self.capacity / per_round))


@dataclass
class ImaginationModels:
    """The four fitted pieces; a method uses only the ones its directions and filter need."""

    forward_model: DynamicsModel | None = None
    backward_model: DynamicsModel | None = None
    forward_policy: RolloutPolicy | None = None
    backward_policy: RolloutPolicy | None = None

    def require(self, config: ImaginationConfig) -> None:
        need = {"forward": ["forward_model", "forward_policy"], "backward": ["backward_model", "backward_policy"]}
        missing = [n for d in config.directions for n in need[d] if getattr(self, n) is None]
        if config.method == "cabi":
            missing += [n for n in ("forward_model", "backward_model") if getattr(self, n) is None]
        if missing:
            raise ValueError(f"method {config.method!r} needs {sorted(set(missing))}")
        elites = {m.num_elites for m in (self.forward_model, self.backward_model) if m is not None}
        if config.method == "cabi" and len(elites) > 1:
            raise ValueError("the double check pairs elites by position: both ensembles need the same number of elites")


ProgressFn = Callable[[int, int], None]  # (round done, rounds total)


def rollout_signature(config: ImaginationConfig) -> dict:
    """What decides a config's rollouts, as opposed to what it keeps of them (its filter, and how
    many rounds its FIFO takes): configs with equal signatures roll out the same samples from the
    same random draws (the filter draws none, and rounds are drawn in order), so one rollout
    serves them all and each keeps its own share of it."""
    kept = {"method", "keep_percent", "rounds", "capacity", "skip_discarded_rounds"}
    return {
        **config.model_dump(mode="json", exclude=kept),
        "directions": list(config.directions),
        "checked_by": list(config.model_directions),  # the double check draws from the other model
        "spread": _needs_spread(config),  # every elite evaluated on every row
    }


def shares_rollouts(a: ImaginationConfig, b: ImaginationConfig) -> bool:
    """Whether ``b`` keeps a share of ``a``'s rollouts: a k sweep, and CABI beside BOMI and EV-k."""
    return rollout_signature(a) == rollout_signature(b)


def _needs_spread(config: ImaginationConfig) -> bool:
    return config.method == "ev" or config.reward_penalty > 0


def imagine(
    data: Transitions,
    models: ImaginationModels,
    config: ImaginationConfig | None = None,
    seed: int = 0,
    progress: ProgressFn | None = None,
) -> Transitions:
    """Generate the model buffer D_model from the real ``data``.

    Extras per sample: ``direction`` (0 forward, 1 backward), ``step`` (1-based rollout step),
    ``deviation`` (double-check deviation; NaN when the other direction's model is absent),
    ``variance`` (elite-mean variance; NaN unless computed), ``round`` and ``elite`` (the
    member of the generating ensemble that produced the sample).
    """
    return imagine_together(data, models, [config or ImaginationConfig()], seed, progress)[0]


def imagine_together(
    data: Transitions,
    models: ImaginationModels,
    configs: Sequence[ImaginationConfig],
    seed: int = 0,
    progress: ProgressFn | None = None,
) -> list[Transitions]:
    """The buffers of several configs that share their rollouts (:func:`shares_rollouts`), from
    one rollout: each equals what :func:`imagine` makes of it alone, sample for sample. The rounds
    run are the most any config's FIFO keeps; a config takes the rounds its own FIFO keeps."""
    if not configs:
        raise ValueError("imagine_together needs at least one config")
    first = configs[0]
    for config in configs:
        if not shares_rollouts(first, config):
            raise ValueError(
                f"{config.filter_name} does not share {first.filter_name}'s rollouts: "
                "only the filter and the amounts kept may differ"
            )
        models.require(config)
    gen = torch.Generator().manual_seed(seed)
    rounds = [c.effective_rounds() for c in configs]
    parts: list[list[Transitions]] = [[] for _ in configs]
    total = max(rounds)
    for r in range(total):
        for direction in first.directions:
            for step in _rollout(data, models, first, direction, r, gen):
                for config, taken, out in zip(configs, rounds, parts, strict=True):
                    if r < taken:
                        out.append(step.kept(config))
        if progress is not None:
            progress(r + 1, total)
    return [_newest(out, config.capacity, data) for config, out in zip(configs, parts, strict=True)]


def _newest(parts: list[Transitions], capacity: int, data: Transitions) -> Transitions:
    """The FIFO's content: the newest ``capacity`` samples of ``parts``."""
    if not parts:
        return _empty(data)
    buffer = Transitions.concat(parts)
    if len(buffer) > capacity:
        buffer = buffer.take(slice(len(buffer) - capacity, None))
    return buffer


@dataclass
class StepCandidates:
    """Every sample of one rollout step, before any filter: what each config's filter picks from."""

    states: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor  # penalised, as every config of one rollout shares its penalty
    next_states: torch.Tensor
    deviation: torch.Tensor | None
    variance: torch.Tensor | None
    elites: torch.Tensor  # the generating member of each row
    direction: str
    step: int
    round_index: int

    def kept(self, config: ImaginationConfig) -> Transitions:
        """The rows ``config``'s filter keeps, in row order, in host memory."""
        n = len(self.states)
        score = {"cabi": self.deviation, "ev": self.variance}.get(config.method)
        rows = keep_smallest(score, config.kept_per_step(), n).to(self.states.device)
        nan = torch.full((n,), float("nan"), device=self.states.device)
        return Transitions(
            _host(self.states[rows]),
            _host(self.actions[rows]),
            _host(self.rewards[rows]),
            _host(self.next_states[rows]),
            np.zeros(len(rows), np.float32),
            extras={
                "direction": np.full(len(rows), DIRECTION_CODES[self.direction], np.int8),
                "step": np.full(len(rows), self.step, np.int16),
                "deviation": _host(nan if self.deviation is None else self.deviation, rows),
                "variance": _host(nan if self.variance is None else self.variance, rows),
                "round": np.full(len(rows), self.round_index, np.int32),
                "elite": _host(self.elites[rows]).astype(np.int8),
            },
        )


def _rollout(
    data: Transitions,
    models: ImaginationModels,
    config: ImaginationConfig,
    direction: str,
    round_index: int,
    gen: torch.Generator,
) -> Iterator[StepCandidates]:
    """One round in one direction: H steps from ``rollout_batch`` real start states, every
    sample of each step (the filter is the caller's)."""
    forward = direction == "forward"
    model = models.forward_model if forward else models.backward_model
    checker = models.backward_model if forward else models.forward_model
    policy = models.forward_policy if forward else models.backward_policy
    horizon = config.forward_horizon if forward else config.backward_horizon
    if model is None or policy is None:
        raise ValueError(f"imagining {direction} needs the {direction} model and rollout policy")
    pool = data.observations if forward else data.next_observations
    starts = torch.randint(len(pool), (config.rollout_batch,), generator=gen)
    device = model.device
    anchor = torch.as_tensor(pool)[starts].to(device)
    model_elites = torch.as_tensor(model.elites).to(device)
    need_spread = _needs_spread(config)
    for step in range(1, horizon + 1):
        actions = policy.sample(anchor, gen)
        elite_pos = torch.randint(model.num_elites, (len(anchor),), generator=gen).to(device)
        # every elite on every row once, when the penalty or EV needs them all: the sample reuses them
        outputs = model.elite_outputs(anchor, actions) if need_spread else None
        other, reward = model.sample(anchor, actions, elite_pos, gen, elite_outputs=outputs)
        deviation = double_check_deviation(checker, anchor, other, actions, elite_pos, gen)
        variance, uncertainty = _spread(outputs, anchor, config.uncertainty) if outputs is not None else (None, None)
        if config.reward_penalty > 0:
            assert uncertainty is not None  # need_spread holds
            reward = reward - config.reward_penalty * uncertainty
        states, next_states = (anchor, other) if forward else (other, anchor)
        yield StepCandidates(
            states,
            actions,
            reward,
            next_states,
            deviation,
            variance,
            model_elites[elite_pos],
            direction,
            step,
            round_index,
        )
        anchor = other  # continue from every next state, rejected ones too


def _host(values: torch.Tensor, rows: torch.Tensor | None = None) -> np.ndarray:
    """``values`` (at ``rows``) as a numpy array in host memory, whatever device computed them."""
    return (values if rows is None else values[rows]).cpu().numpy()


def double_check_deviation(
    checker: DynamicsModel | None,
    anchor: torch.Tensor,
    other: torch.Tensor,
    actions: torch.Tensor,
    elite_pos: torch.Tensor,
    gen: torch.Generator,
) -> torch.Tensor | None:
    """Reconstruct the anchor through the other direction's model (same elite position)."""
    if checker is None:
        return None
    reconstructed, _ = checker.sample(other, actions, elite_pos, gen)
    return ((anchor - reconstructed) ** 2).mean(-1)


def _spread(
    outputs: tuple[torch.Tensor, torch.Tensor], anchor: torch.Tensor, uncertainty: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(EV-k's score: the variance across elites of the mean state, averaged over dimensions; the
    reward penalty's u) from every elite's (mean, log-std) of [other - anchor, reward]."""
    deltas, logstd = outputs
    states = anchor.unsqueeze(0) + deltas[..., :-1]
    variance = states.var(0, unbiased=False).mean(-1)
    return variance, penalty_uncertainty(states, logstd, uncertainty)


def penalty_uncertainty(states: torch.Tensor, logstd: torch.Tensor, uncertainty: str) -> torch.Tensor:
    """u per row from the elites' mean states (E, N, obs) and log-stds (E, N, obs + 1): the largest
    distance of an elite's mean state from the elites' average mean (``disagreement``), or the
    largest norm of an elite's predicted std over state and reward (``aleatoric``)."""
    if uncertainty == "disagreement":
        return (states - states.mean(0, keepdim=True)).norm(dim=-1).max(0).values
    if uncertainty == "aleatoric":
        return logstd.exp().norm(dim=-1).max(0).values
    raise ValueError(f"unknown uncertainty {uncertainty!r}; choose disagreement or aleatoric")


def keep_smallest(score: torch.Tensor | None, keep: int, n: int) -> torch.Tensor:
    """Indices of the ``keep`` smallest scores (all rows when unfiltered), in row order."""
    if score is None or keep >= n:
        return torch.arange(n)
    if keep == 0:
        return torch.empty(0, dtype=torch.long)
    rows = torch.topk(score, keep, largest=False, sorted=False).indices
    return rows.sort().values


def _empty(data: Transitions) -> Transitions:
    z = lambda *shape: np.zeros(shape, np.float32)  # noqa: E731
    return Transitions(
        z(0, data.obs_dim),
        z(0, data.act_dim),
        z(0),
        z(0, data.obs_dim),
        z(0),
        extras={
            "direction": np.zeros(0, np.int8),
            "step": np.zeros(0, np.int16),
            "deviation": z(0),
            "variance": z(0),
            "round": np.zeros(0, np.int32),
            "elite": np.zeros(0, np.int8),
        },
    )
