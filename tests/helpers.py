"""Shared test helpers: small synthetic systems with known answers, tiny learner and cell
settings, the trainers and command-line runs several test modules repeat, and store probes."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from cabi_core.pipeline.config import CellRequest
from cabi_core.storage import store
from cabi_core.training.job import TrainingJob, train_offline, train_offline_seeds
from cabi_core.training.settings import TrainConfig
from cabi_core.transitions import Transitions
from deployments import stack

REPO_ROOT = Path(__file__).resolve().parents[1]

A = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [-0.1, 0.0, 0.95]])
B = np.array([[0.3, 0.0], [0.0, 0.3], [0.2, -0.2]])
W = np.array([1.0, -0.5, 0.25])


def linear_gaussian(n: int, noise: float = 0.05, seed: int = 0) -> Transitions:
    """s' = A s + B a + N(0, noise^2 I), r = w.s + 0.5 |a|^2 (noise-free): a known system."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 3))
    a = rng.uniform(-1, 1, (n, 2))
    nxt = s @ A.T + a @ B.T + noise * rng.standard_normal((n, 3))
    r = s @ W + 0.5 * (a**2).sum(-1)
    return Transitions(s, a, r, nxt, np.zeros(n))


def linear_step(s: np.ndarray, a: np.ndarray):
    """The noise-free mean of ``linear_gaussian``: (s', r, done)."""
    nxt = s @ A.T + a @ B.T
    r = s @ W + 0.5 * (a**2).sum(-1)
    return nxt.astype(np.float32), r.astype(np.float32), np.zeros(len(s), bool)


class Bandit(gym.Env):
    """One step: s ~ U[−1, 1]², reward −(a − 0.5 s₀)², then terminated."""

    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.s, {}

    def step(self, action):
        r = -float((np.asarray(action)[0] - 0.5 * self.s[0]) ** 2)
        return self.s, r, True, False, {}


TINY_LEARNERS = {
    "td3_bc": {"hidden_dim": 16},
    "bcq": {"vae_hidden": (16, 16), "actor_hidden": (16, 16), "critic_hidden": (16, 16)},
    "iql": {"hidden_dim": 16, "actor_dropout": 0.1, "max_steps": 60, "reward_scaling": "return_range"},
}


def bandit_data(n: int, seed: int) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 1))
    rew = -((act - 0.5 * obs[:, :1]) ** 2)[:, 0]
    nxt = rng.uniform(-1, 1, (n, 2))
    return Transitions(obs, act, rew, nxt, (rng.random(n) < 0.3).astype(np.float32))


REAL, IMAGINED = bandit_data(500, 0), bandit_data(300, 1)


def train_tiny(base: str, ckpt: Path | None, steps: int = 60, stop_after: int | None = None, seed: int = 3):
    """A fresh process-like start: new learner and sampler objects each call."""
    cfg = TrainConfig(steps=steps, batch_size=32, eta=0.5, eval_every=20, eval_episodes=3, last_evals=2, seed=seed)
    job = TrainingJob.on_data(
        base,
        REAL,
        cfg,
        imagined=IMAGINED,
        episode_returns=np.array([-3.0, -1.0]),
        checkpoints=[ckpt],
        env_factory=Bandit,
        learner_config=TINY_LEARNERS[base],
        normalizer=lambda r: 100 * (r + 1),
        progress=False,
    )
    return train_offline(job, stop_after=stop_after)


def weights(learner) -> dict[str, torch.Tensor]:
    out = {}
    for name, module in learner.modules().items():
        for k, v in module.state_dict().items():
            out[f"{name}.{k}"] = v
    for name, opt in learner.optimizers().items():
        for pid, st in opt.state_dict().get("state", {}).items():
            for k, v in st.items():
                out[f"{name}.{pid}.{k}"] = torch.as_tensor(v)
    return out


def assert_bitwise_equal(a, b):
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


SMALL = {"hidden_dim": 32}
STACK_TRAIN = TrainConfig(steps=60, batch_size=32, eta=0.5, eval_every=20, eval_episodes=3, last_evals=2)
SEEDS = [3, 4, 5]


def train_stacked(tmp_path, steps=60, stop_after=None, seeds=SEEDS, precision="fp32"):
    paths = [tmp_path / f"seed{s}.pt" for s in seeds]
    job = bandit_job(
        "td3_bc", STACK_TRAIN.model_copy(update={"steps": steps}), seeds, checkpoints=paths, precision=precision
    )
    stack, results = train_offline_seeds(job, stop_after=stop_after)
    return stack, results, paths


def train_one_seed(seed, ckpt=None, steps=60):
    return train_offline(
        bandit_job("td3_bc", STACK_TRAIN.model_copy(update={"steps": steps, "seed": seed}), checkpoints=[ckpt])
    )


def bandit_job(base: str, train: TrainConfig, seeds=None, learner_config=SMALL, **fields) -> TrainingJob:
    """A job on the bandit's real and imagined data (``fields``: the job's or ``on_data``'s)."""
    return TrainingJob.on_data(
        base,
        REAL,
        train,
        seeds,
        imagined=IMAGINED,
        env_factory=Bandit,
        learner_config=learner_config,
        normalizer=lambda r: 100 * (r + 1),
        progress=False,
        **fields,
    )


def max_gap(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """The largest absolute difference between two learners' tensors (exactness, distinctness)."""
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def damage(path: Path, how: str, rng: random.Random) -> None:
    """``truncate`` (to a random shorter length), ``garbage`` (random bytes, same length),
    ``delete``, or ``tensor`` (16 bytes overwritten mid-file: inside a checkpoint's data, which
    torch alone loads without noticing)."""
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: rng.randrange(len(data))])
    elif how == "garbage":
        path.write_bytes(rng.randbytes(len(data)))
    elif how == "delete":
        path.unlink()
    elif how == "tensor":
        start = len(data) // 2
        path.write_bytes(data[:start] + rng.randbytes(16) + data[start + 16 :])
    else:
        raise ValueError(f"unknown damage {how!r}")


CLI_TINY = [
    "--set",
    "dynamics.epochs=3",
    "--set",
    "cvae.max_steps=200",
    "--set",
    "train.steps=300",
    "--set",
    "train.eval_every=150",
]


def cli_env(tmp_path: Path, api_url: str | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("CABI_DATASET_DIR", "D4RL_DATASET_DIR", "PREFECT_API_URL")}
    env.update(
        HOME=str(tmp_path / "home"),
        CABI_DOWNLOAD="0",
        OMP_NUM_THREADS="1",
        PREFECT_HOME=str(tmp_path / "prefect"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
    )
    if api_url:
        env["PREFECT_API_URL"] = api_url
    return env


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


QUICK_CELL_ARGS = ["--task", "riskworld-random", "--preset", "quick", *CLI_TINY]


def run_quick_cell(root: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "flows.single", *QUICK_CELL_ARGS, "--root", str(root)],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=400,
    )


def committed_groups(root: Path) -> dict[str, dict]:
    """group → (token, checksums) of every committed stage group under the root."""
    out = {}
    for path in sorted(root.glob("*/*.zarr")):
        zroot = store.open_root(path, mode="r")
        for stage in zroot.group_keys():
            if stage == "results":
                continue
            for slot in zroot[stage].group_keys():
                attrs = zroot[f"{stage}/{slot}"].attrs
                if store.committed_token(zroot, f"{stage}/{slot}", attrs.get("key", ""), verify=True):
                    out[f"{path.name}/{stage}"] = {"token": attrs["token"], "checksums": attrs["checksums"]}
    return out


CELL_OVERRIDES = {"dynamics": {"epochs": 3}, "cvae": {"max_steps": 200}, "train": {"steps": 300, "eval_every": 150}}
STAGES = 10  # dataset, 2 x (dynamics, elites, cvae), imagine, train, evaluate


def tiny_cell(seed: int = 0, **kwargs):
    return CellRequest(task="riskworld-random", seed=seed, preset="quick", overrides=CELL_OVERRIDES, **kwargs).resolve()


def task_states(flow_run_id, expected: int, timeout: float = 30.0) -> Counter:
    """(task name prefix, state name) counts of a flow run; states arrive asynchronously."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    deadline = time.monotonic() + timeout
    with get_client(sync_client=True) as client:
        while True:
            runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))
            final = [r for r in runs if r.state is not None and r.state.is_final()]
            if len(final) >= expected or time.monotonic() > deadline:
                return Counter((r.name.rsplit("-", 1)[0], r.state.name) for r in final)
            time.sleep(0.5)


def run_cell(cfg, root):
    from flows.single import cell_flow

    state = cell_flow(cell=cfg, root=str(root), return_state=True)
    assert state.is_completed(), state
    return state.result(), state.state_details.flow_run_id


def prefect_cli(state: Path, api_url: str, *args: str, timeout: float = 400) -> subprocess.CompletedProcess:
    env = stack.prefect_env(state, api_url)
    return subprocess.run(
        [sys.executable, "-m", "prefect", *args],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def client_for(api_url: str):
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    class _Client:
        def __enter__(self):
            self._settings = temporary_settings({PREFECT_API_URL: api_url})
            self._settings.__enter__()
            self._client = get_client(sync_client=True)
            return self._client.__enter__()

        def __exit__(self, *exc):
            self._client.__exit__(*exc)
            self._settings.__exit__(*exc)

    return _Client()


class S3Server:
    """moto's S3-compatible server on 127.0.0.1 at a free port, started and stopped by pid, with
    the environment that points s3fs and botocore at it (``AWS_ENDPOINT_URL``, test credentials)."""

    def __init__(self, log: Path) -> None:
        self.port = stack.free_port()
        self.endpoint = f"http://127.0.0.1:{self.port}"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self._wait()

    def _wait(self, timeout: float = 60.0) -> None:
        import socket

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"moto server exited ({self.proc.returncode})")
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.2)
        raise TimeoutError("moto server did not listen")

    def env(self) -> dict[str, str]:
        return {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_DEFAULT_REGION": "us-east-1",
        }

    def client(self):
        import botocore.session

        return botocore.session.get_session().create_client(
            "s3",
            endpoint_url=self.endpoint,
            aws_access_key_id="testing",
            aws_secret_access_key="testing",
            region_name="us-east-1",
        )

    def bucket(self, name: str, versioned: bool = False) -> str:
        client = self.client()
        client.create_bucket(Bucket=name)
        if versioned:
            client.put_bucket_versioning(Bucket=name, VersioningConfiguration={"Status": "Enabled"})
        return name

    def stop(self) -> None:
        stack.stop_pid(self.proc.pid, timeout=10)
        self.proc.wait(timeout=10)
