"""The device setting: resolved once at the edge, refused in one line where this machine lacks it,
and threaded to every stage (the ensembles, the CVAEs, imagination, the learner and the evaluation)
and into every group's provenance. The CUDA path needs a GPU, so the threading is checked twice:
on torch's shape-only ``meta`` device (every model lands where it is asked to), and by a real cell
asked explicitly for ``cpu`` (every stage is handed that device and records it)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cabi_core.agents import STACKED, make_learner
from cabi_core.agents.base import to_host
from cabi_core.hardware import DeviceUnavailable, device_info, resolve_device
from cabi_core.models.cvae import ConditionalVAE, CVAEConfig, RolloutPolicy
from cabi_core.models.dynamics import DynamicsConfig, DynamicsModel, GaussianEnsemble
from cabi_core.pipeline import stages, train_stage
from cabi_core.pipeline.config import CellRequest
from cabi_core.storage import store
from cabi_core.training.mixing import MixedSampler
from tests.helpers import REPO_ROOT, bandit_data, cli_env

META = torch.device("meta")
NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
TINY = {"dynamics": {"epochs": 1}, "cvae": {"max_steps": 50}, "train": {"steps": 60, "eval_every": 60}}


@NO_GPU
def test_auto_is_the_cpu_here_and_cpu_is_always_there():
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    assert device_info(resolve_device("cpu")) == {"device": "cpu"}


@NO_GPU
@pytest.mark.parametrize("setting", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_a_gpu_is_refused_in_one_line(setting):
    with pytest.raises(DeviceUnavailable, match="sees no GPU") as err:
        resolve_device(setting)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("setting", ["gpu", "cuda:x", "mps"])
def test_a_device_that_is_no_setting_is_refused(setting):
    with pytest.raises(DeviceUnavailable, match="auto, cpu, cuda or cuda:N"):
        resolve_device(setting)


def _cli(module: str, args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=REPO_ROOT,
        env=cli_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )


@NO_GPU
@pytest.mark.parametrize(
    "module, args",
    [
        ("flows.single", ["--task", "riskworld-random", "--preset", "quick"]),
        ("flows.grid", ["--datasets", "riskworld-random", "--seeds", "0", "--preset", "quick"]),
    ],
)
def test_the_commands_refuse_cuda_here_before_anything_starts(module, args, tmp_path):
    root = tmp_path / "root"
    out = _cli(module, [*args, "--root", str(root), "--device", "cuda"], tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "sees no GPU" in lines[0], out.stderr
    assert not root.exists() or not any(root.rglob("*.zarr"))


def _on(tensors, device: torch.device) -> bool:
    tensors = list(tensors)
    return bool(tensors) and all(t.device.type == device.type for t in tensors)


def test_the_ensemble_the_cvae_and_the_batches_are_where_they_are_asked_to_be():
    config = DynamicsConfig(ensemble_size=3, num_elites=2, hidden_units=8)
    ensemble = GaussianEnsemble(5, 4, config)
    arrays = {k: v.numpy() for k, v in ensemble.state_dict().items()}
    meta = {"direction": "forward", "obs_dim": 3, "act_dim": 2, "config": config.model_dump(), "elites": [0, 1]}
    model = DynamicsModel.from_arrays(arrays, meta, device=META)
    assert model.device == META and _on(model.network.state_dict().values(), META)

    cvae_config = CVAEConfig(hidden_units=8)
    cvae = ConditionalVAE(3, 2, np.ones(2, np.float32), cvae_config)
    policy_meta = {"direction": "forward", "config": cvae_config.model_dump(), "cond_dim": 3, "act_dim": 2}
    policy = RolloutPolicy.from_arrays({k: v.numpy() for k, v in cvae.state_dict().items()}, policy_meta, META)
    assert _on(policy.network.state_dict().values(), META)

    sampler = MixedSampler(bandit_data(50, 0), None, batch_size=8, device=META)
    assert _on(sampler.real.values(), META)


@pytest.mark.parametrize("base", ["td3_bc", "bcq", "iql"])
def test_a_learner_and_its_stack_are_where_they_are_asked_to_be(base):
    learners = [make_learner(base, 2, 1, seed=s).to(META) for s in (0, 1)]
    for learner in learners:
        tensors = [p for m in learner.modules().values() for p in m.parameters()]
        assert learner.device == META and _on([*tensors, learner.obs_mean, learner.obs_std], META)
    stack = STACKED[base](learners, [torch.Generator().manual_seed(s) for s in (0, 1)])
    params = [p for v in vars(stack).values() if isinstance(v, torch.nn.Module) for p in v.parameters()]
    assert stack.device == META and _on([*params, stack.obs_mean, stack.reward_scale], META)


def test_a_cpu_learner_state_is_the_very_object_it_always_was():
    """So torch.save writes the bytes it always wrote (the store's learner_state is unchanged)."""
    learner = make_learner("td3_bc", 2, 1, seed=0)
    modules = {k: m.state_dict() for k, m in learner.modules().items()}
    assert to_host(modules) is modules


def test_a_cell_asked_for_the_cpu_hands_it_to_every_stage(tmp_path, prefect_harness, monkeypatch):
    seen: dict[str, set[str]] = {}

    def spy(module, name, where):
        real = getattr(module, name)

        def wrapped(*args, **kwargs):
            out = real(*args, **kwargs)
            seen.setdefault(name, set()).add(where(args, out))
            return out

        monkeypatch.setattr(module, name, wrapped)

    spy(stages, "fit_dynamics", lambda args, out: str(out[0].device))
    spy(stages, "fit_rollout_policy", lambda args, out: str(out[0].network.max_action.device))
    spy(stages, "imagine_together", lambda args, out: str(args[1].forward_model.device))
    spy(train_stage, "train_offline", lambda args, out: str(out[0].device))
    spy(train_stage, "load_learner", lambda args, out: str(out[0].device))
    cfg = CellRequest(task="riskworld-random", preset="quick", overrides=TINY).resolve()
    from flows.single import cell_flow

    state = cell_flow(cell=cfg, root=str(tmp_path), device="cpu", return_state=True)
    assert state.is_completed(), state
    assert len(seen) == 5 and all(devices == {"cpu"} for devices in seen.values()), seen
    devices = {}
    for path in sorted((tmp_path / "riskworld-random").glob("*.zarr")):
        root = store.open_root(path, mode="r")
        for stage in root.group_keys():
            for slot in root[stage].group_keys():
                devices[f"{path.name}/{stage}/{slot}"] = root[f"{stage}/{slot}"].attrs["provenance"].get("device")
    # the dataset, 2 x (dynamics, elites, cvae), imagine, train, evaluate and the cell's record
    assert len(devices) == 11 and set(devices.values()) == {"cpu"}, json.dumps(devices, indent=1)


def test_a_state_saved_on_the_cpu_loads_into_a_learner_on_another_device():
    """A checkpoint holds host tensors; loading it casts weights and Adam's moments onto the
    learner's device (what a run checkpointed on the CPU and resumed on a GPU relies on)."""
    data = bandit_data(50, 0)
    learner = make_learner("td3_bc", 2, 1, seed=0)
    learner.prepare(data)
    sampler = MixedSampler(data, None, batch_size=8)
    for _ in range(2):
        learner.update(sampler.sample())
    moved = make_learner("td3_bc", 2, 1, seed=1).to(META)
    moved.load_state_dict(learner.state_dict())
    moments = [s["exp_avg"] for s in moved.critic_opt.state.values()]
    critic_params = [*moved.critic1.parameters(), *moved.critic2.parameters()]
    assert moved.total_updates == 2 and len(moments) == len(critic_params) and _on(moments, META)
    assert _on([*moved.critic1.parameters(), moved.obs_mean], META)
