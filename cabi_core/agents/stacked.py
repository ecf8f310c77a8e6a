"""Several seeds' networks as one batched computation, in the single learner's own format.

A :class:`StackedMLP` holds S independent copies of one ``base.mlp`` (same widths, each seed its
own weights) and evaluates them with one batched matmul per layer: x (S, B, in) → (S, B, out).
Weights are stored (S, in, out) so that ``baddbmm`` needs no transpose (measured ~1.4× faster
than (S, out, in) on these CPUs).

Nothing here owns a format of its own: :meth:`StackedMLP.from_mlps` stacks ordinary
``nn.Sequential`` networks and :meth:`StackedMLP.member_state` gives seed i's back as the
``nn.Sequential`` state dict, and :func:`member_adam_state` / :func:`stack_adam_states` do the
same for Adam. So a seed trained in a stack checkpoints exactly as a single-seed learner does,
and either layout can continue the other's checkpoint. The parameter order of a stack is the
order of the single network's ``parameters()`` (w0, b0, w1, b1, …), which is what lets optimiser
states be sliced by index. Adam is element-wise, so one Adam over the stacked tensors is S
independent Adams.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from torch import nn

from cabi_core.agents.base import Batch, learner_state
from cabi_core.hardware import autocast


class StackedMLP(nn.Module):
    """S copies of a Linear → ReLU → … → Linear network; dropout is not supported here."""

    def __init__(self, weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor], keys: Sequence[str]) -> None:
        super().__init__()
        self.keys = list(keys)  # the Linear layers' names inside the nn.Sequential ("0", "2", …)
        self.params = nn.ParameterList()
        for w, b in zip(weights, biases, strict=False):
            self.params.append(nn.Parameter(w.detach().clone().contiguous()))  # (S, in, out)
            self.params.append(nn.Parameter(b.detach().clone().contiguous()))  # (S, 1, out)

    @classmethod
    def from_mlps(cls, mlps: Sequence[nn.Sequential]) -> StackedMLP:
        for m in mlps:
            bad = [type(layer).__name__ for layer in m if not isinstance(layer, (nn.Linear, nn.ReLU))]
            if bad:
                raise ValueError(f"a StackedMLP holds Linear/ReLU networks only, found {sorted(set(bad))}")
        keys = [name for name, layer in mlps[0].named_children() if isinstance(layer, nn.Linear)]
        layers = [[getattr(m, k) for k in keys] for m in mlps]
        weights = [torch.stack([seed[j].weight.detach().t() for seed in layers]) for j in range(len(keys))]
        biases = [torch.stack([seed[j].bias.detach()[None] for seed in layers]) for j in range(len(keys))]
        return cls(weights, biases, keys)

    @property
    def n_seeds(self) -> int:
        return self.params[0].shape[0]

    def forward(self, x: torch.Tensor, bf16_hidden: bool = False) -> torch.Tensor:
        """(S, B, in) → (S, B, out). ``bf16_hidden``: the hidden layers under bfloat16 autocast and
        the output layer in float32 on the up-cast activations, as ``base.mlp_forward(bf16=True)``."""
        n = len(self.keys)
        if bf16_hidden:
            with autocast(x.device):
                x = self._layers(x, range(n - 1))
            return self._layers(x.float(), [n - 1])
        return self._layers(x, range(n))

    def _layers(self, x: torch.Tensor, indices: Sequence[int]) -> torch.Tensor:
        last = len(self.keys) - 1
        for j in indices:
            x = torch.baddbmm(self.params[2 * j + 1], x, self.params[2 * j])
            if j < last:
                x = torch.relu(x)
        return x

    def member_state(self, i: int, prefix: str = "") -> dict[str, torch.Tensor]:
        """Seed i's weights as the state dict of the original ``nn.Sequential`` (under ``prefix``)."""
        out = {}
        for j, k in enumerate(self.keys):
            out[f"{prefix}{k}.weight"] = self.params[2 * j][i].t().contiguous().clone()
            out[f"{prefix}{k}.bias"] = self.params[2 * j + 1][i, 0].clone()
        return out


def to_member(stacked: torch.Tensor, i: int) -> torch.Tensor:
    """Seed i's slice of a stacked tensor in the single network's layout (see :class:`StackedMLP`)."""
    if stacked.ndim == 3 and stacked.shape[1] == 1:  # bias (S, 1, out) → (out,)
        return stacked[i, 0].clone()
    if stacked.ndim == 3:  # weight (S, in, out) → (out, in)
        return stacked[i].t().contiguous().clone()
    return stacked[i].clone()  # (S, d) → (d,): plain per-seed vectors


def from_members(tensors: Sequence[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """Stack single-layout tensors into the layout of ``like`` (the inverse of :func:`to_member`)."""
    if like.ndim == 3 and like.shape[1] == 1:
        return torch.stack([t[None] for t in tensors])
    if like.ndim == 3:
        return torch.stack([t.t() for t in tensors]).contiguous()
    return torch.stack(list(tensors))


# The param-group entries that pick Adam's kernel, not its update: a stack may run another kernel
# than its seeds did, and gives each seed back the kernel it came with.
ADAM_KERNEL_FLAGS = ("fused", "foreach")


def runs_fused_adam(precision: str) -> bool:
    """Whether a stack in ``precision`` runs Adam's fused kernel: in bf16, whose rounding already
    differs from the seeds alone; fp32 keeps the seeds' kernel, to match them to float rounding."""
    return precision == "bf16"


def use_fused_kernel(opt: torch.optim.Optimizer) -> None:
    """Switch ``opt`` to Adam's fused kernel, its step counts beside their parameters (where the
    fused kernel keeps them; CUDA's needs them on the device)."""
    for group in opt.param_groups:
        group["fused"], group["foreach"] = True, False
        for param in group["params"]:
            state = opt.state.get(param, {})
            if "step" in state:
                state["step"] = state["step"].to(device=param.device, dtype=torch.float32)


def member_adam_state(opt: torch.optim.Optimizer, i: int, kernel: dict[str, Any] | None = None) -> dict[str, Any]:
    """Seed i's share of an Adam over stacked parameters, as the single learner's Adam state dict
    (with ``kernel``'s flags in its param groups when given: the single learner's own)."""
    full = opt.state_dict()
    state = {
        idx: {k: (to_member(v, i) if k != "step" else v.clone()) for k, v in s.items()}
        for idx, s in full["state"].items()
    }
    groups = [{**g, **(kernel or {})} for g in full["param_groups"]]
    return {"state": state, "param_groups": groups}


def stack_adam_states(opt: torch.optim.Optimizer, states: Sequence[dict[str, Any]]) -> None:
    """Load S single-learner Adam states into ``opt`` (an Adam over the stacked parameters)."""
    params = [p for g in opt.param_groups for p in g["params"]]
    first = states[0]
    if any(s["param_groups"] != first["param_groups"] for s in states):
        raise ValueError("the seeds' optimiser settings differ; they cannot share one stacked optimiser")
    steps = {int(s["state"][idx]["step"]) for s in states for idx in s["state"]}
    if len(steps) > 1:
        raise ValueError(f"the seeds' optimisers are at different steps {sorted(steps)}")
    merged: dict[int, dict[str, torch.Tensor]] = {}
    for idx in first["state"]:
        like = params[int(idx)]
        merged[int(idx)] = {
            k: (
                first["state"][idx][k].clone()
                if k == "step"
                else from_members([s["state"][idx][k] for s in states], like)
            )
            for k in first["state"][idx]
        }
    opt.load_state_dict({"state": merged, "param_groups": first["param_groups"]})


def stack_batches(
    batches: Sequence[Batch], obs_mean: torch.Tensor, obs_std: torch.Tensor, reward_scale: torch.Tensor, normalize: bool
) -> Batch:
    """Seed s's raw batch is ``batches[s]``; the (S, B, ·) batch as the networks see it, with each
    seed's own state statistics (S, 1, obs) and reward scale (S, 1), as ``Learner.preprocess``."""
    obs = torch.stack([b.observations for b in batches])
    next_obs = torch.stack([b.next_observations for b in batches])
    if normalize:
        obs, next_obs = (obs - obs_mean) / obs_std, (next_obs - obs_mean) / obs_std
    rewards = torch.stack([b.rewards for b in batches]) * reward_scale
    return Batch(
        obs, torch.stack([b.actions for b in batches]), rewards, next_obs, torch.stack([b.terminals for b in batches])
    )


class SeedStack:
    """What every stacked learner shares; a subclass builds its stacked networks and optimisers
    after :meth:`_adopt` and names them for :meth:`member_state`.

    The contract: the seeds come as S single learners with one config and one update count (fresh,
    or loaded from checkpoints) and one torch Generator each, which replaces the global RNG the
    single learner draws its noise from (drawn on the CPU and moved to the seeds' device, so a seed
    draws the same noise on every device). Each seed's state is read back in the single learner's
    own format (:meth:`member_state`), in host memory, so the unit of checkpointing stays one seed.
    ``precision="bf16"`` runs the networks under bfloat16 autocast (losses, optimiser and
    weights stay float32) and each Adam as one fused kernel per parameter (the same update up to
    float rounding; 1.03–1.16x a stacked update on an AMX CPU): a different computation, for the
    caller to choose after its guard (:func:`runs_fused_adam`).
    """

    name: ClassVar[str]
    single: ClassVar[type]  # the single-seed learner whose format the seeds are kept in

    def _adopt(self, learners: Sequence[Any], generators: Sequence[torch.Generator], precision: str) -> None:
        first = learners[0]
        if len(generators) != len(learners):
            raise ValueError("one noise generator per seed is needed")
        if any(member.config != first.config or member.total_updates != first.total_updates for member in learners):
            raise ValueError("seeds trained together need the same config and the same update count")
        self.config = first.config
        self.obs_dim, self.act_dim, self.precision = first.obs_dim, first.act_dim, precision
        self.fused_adam = runs_fused_adam(precision)
        self._seed_kernels: dict[str, dict[str, Any]] = {}
        self.device: torch.device = first.device  # the seeds' networks are stacked where they are
        self.total_updates, self.generators = first.total_updates, list(generators)
        self.obs_mean = torch.stack([member.obs_mean for member in learners])[:, None]  # (S, 1, obs)
        self.obs_std = torch.stack([member.obs_std for member in learners])[:, None]
        self.reward_scale = torch.tensor([member.reward_scale for member in learners], device=self.device)[
            :, None
        ]  # (S, 1)

    @property
    def n_seeds(self) -> int:
        return len(self.generators)

    def _stack(self, batches: Sequence[Batch]) -> Batch:
        if len(batches) != self.n_seeds:
            raise ValueError(f"{len(batches)} batches for {self.n_seeds} seeds")
        return stack_batches(batches, self.obs_mean, self.obs_std, self.reward_scale, self.config.normalize_states)

    def _load_adams(self, learners: Sequence[Any], names: Sequence[str]) -> None:
        """Each named stacked Adam takes its seeds' states (and, in bf16, the fused kernel)."""
        for name in names:
            opt = getattr(self, name)
            stack_adam_states(opt, [getattr(member, name).state_dict() for member in learners])
            self._seed_kernels[name] = {k: opt.param_groups[0].get(k) for k in ADAM_KERNEL_FLAGS}
            if self.fused_adam:
                use_fused_kernel(opt)

    def _member_adams(self, i: int, names: Sequence[str]) -> dict[str, dict[str, Any]]:
        """Seed i's share of each named Adam, with the kernel flags the seed came with."""
        return {name: member_adam_state(getattr(self, name), i, self._seed_kernels.get(name)) for name in names}

    def _member_modules(self, i: int) -> dict[str, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def _member_optimizers(self, i: int) -> dict[str, Any]:
        raise NotImplementedError

    def member_state(self, i: int) -> dict:
        """Seed i's complete state in the single learner's ``state_dict`` format."""
        return learner_state(
            self.name,
            self.config,
            self.total_updates,
            self.obs_mean[i, 0],
            self.obs_std[i, 0],
            float(self.reward_scale[i, 0]),
            self._member_modules(i),
            self._member_optimizers(i),
        )

    def member(self, i: int) -> Any:
        """Seed i as a stand-alone single learner (a copy: updating it does not touch the stack)."""
        learner = self.single(self.obs_dim, self.act_dim, self.config).to(self.device)
        learner.load_state_dict(self.member_state(i))
        return learner

    @torch.no_grad()
    def act(self, i: int, observations: Any) -> Any:
        """Seed i's evaluation policy on raw environment observations."""
        return self.member(i).act(observations)
