"""Exact resume: a run stopped (or SIGKILLed) after a checkpoint and restarted ends with bitwise
the same weights and evaluations as an uninterrupted run (CPU, one torch thread).

Run as a script (``python tests/test_resume.py CKPT OUT``) it is the worker of the SIGKILL test.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cabi_core.training.checkpoint import load_checkpoint, save_checkpoint
from cabi_core.training.job import train_offline
from cabi_core.training.settings import TrainConfig
from tests.helpers import assert_bitwise_equal, bandit_job, train_tiny, weights

torch.set_num_threads(1)


@pytest.mark.parametrize("base", ["td3_bc", "bcq", "iql"])
def test_stop_and_resume_is_bitwise_identical(base, tmp_path):
    full, full_res = train_tiny(base, tmp_path / "full.pt")
    assert full_res.completed and [e["step"] for e in full_res.evals] == [20, 40, 60]

    ckpt = tmp_path / "resumed.pt"
    _, part = train_tiny(base, ckpt, stop_after=20)
    assert not part.completed and part.steps == 20
    _, part = train_tiny(base, ckpt, stop_after=40)  # resumed once, stopped again
    assert part.resumed_from == 20 and part.steps == 40
    saved = load_checkpoint(ckpt)["seconds"]  # both processes' training, up to step 40
    resumed, res = train_tiny(base, ckpt)
    assert res.completed and res.resumed_from == 40
    # the time counts every process: the third's own on top of what the checkpoint carried
    assert 0 < saved <= part.seconds and res.seconds > saved

    assert_bitwise_equal(full, resumed)
    assert res.evals == full_res.evals  # same evaluation records, incl. training metrics
    assert res.final_score == full_res.final_score == full_res.evals[-1]["score"]
    assert res.last_mean_score == pytest.approx(np.mean([e["score"] for e in full_res.evals[-2:]]))
    # a different seed really is a different run
    other, _ = train_tiny(base, None, seed=4)
    assert not all(torch.equal(x, y) for x, y in zip(weights(full).values(), weights(other).values(), strict=False))


def test_checkpoint_of_another_run_is_refused(tmp_path):
    ckpt = tmp_path / "c.pt"
    train_tiny("td3_bc", ckpt, stop_after=20)
    with pytest.raises(ValueError, match="another run"):
        train_tiny("td3_bc", ckpt, seed=99)


def test_checkpoint_holds_every_state(tmp_path):
    ckpt = tmp_path / "c.pt"
    train_tiny("iql", ckpt, stop_after=20)
    state = load_checkpoint(ckpt)  # weights_only=True
    assert state["step"] == 20 and len(state["evals"]) == 1
    learner = state["learner"]
    assert {"actor", "value", "critic1", "critic2", "critic1_target", "critic2_target"} <= set(learner["modules"])
    assert {"actor_opt", "value_opt", "critic_opt", "actor_sched"} <= set(learner["optimizers"])
    assert learner["total_updates"] == 20 and learner["reward_scale"] == pytest.approx(500.0)
    assert {"torch", "python", "numpy_legacy"} <= set(state["rng"])
    assert state["sampler"]["rng"]["bit_generator"] == "PCG64"


def test_atomic_write_keeps_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "c.pt"
    save_checkpoint({"step": 1, "w": torch.ones(3)}, path)

    def torn_save(obj, f):
        f.write(b"half a checkpoint")
        raise KeyboardInterrupt  # killed mid-write

    monkeypatch.setattr(torch, "save", torn_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint({"step": 2, "w": torch.zeros(3)}, path)
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temp file left behind


def test_sigkill_and_restart(tmp_path):
    """A real subprocess killed with SIGKILL at a random moment after its first checkpoint."""
    repo = str(Path(__file__).resolve().parents[1])  # the worker imports tests.helpers
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": repo}
    worker = [sys.executable, __file__]
    full = tmp_path / "full"
    subprocess.run([*worker, str(tmp_path / "full.pt"), str(full)], check=True, env=env, timeout=120)

    ckpt, out = tmp_path / "k.pt", tmp_path / "killed"
    proc = subprocess.Popen([*worker, str(ckpt), str(out)], env=env)
    deadline = time.time() + 120
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the worker finished before it could be killed"
    killed_at = load_checkpoint(ckpt)["step"]
    assert 0 < killed_at < 600
    subprocess.run([*worker, str(ckpt), str(out)], check=True, env=env, timeout=120)
    a, b = torch.load(full, weights_only=True), torch.load(out, weights_only=True)
    assert b["resumed_from"] is not None and b["resumed_from"] >= killed_at
    assert a["evals"] == b["evals"]
    assert a["weights"].keys() == b["weights"].keys()
    for k in a["weights"]:
        assert torch.equal(a["weights"][k], b["weights"][k]), k


def _worker(ckpt: str, out: str) -> None:
    torch.set_num_threads(1)
    cfg = TrainConfig(steps=600, batch_size=32, eta=0.5, eval_every=25, eval_episodes=2, seed=11)
    learner, res = train_offline(bandit_job("td3_bc", cfg, learner_config={"hidden_dim": 32}, checkpoints=[ckpt]))
    torch.save({"weights": weights(learner), "evals": res.evals, "resumed_from": res.resumed_from}, out)


if __name__ == "__main__":
    _worker(sys.argv[1], sys.argv[2])


def test_train_task_on_toy_dataset_writes_results_and_resumes(tmp_path):
    """The CLI's task (called without a Prefect server) on the generated RiskWorld set."""
    pytest.importorskip("prefect")
    try:
        from cabi_core.datasets import load_dataset

        load_dataset("riskworld-random")
    except Exception as exc:  # the data layer / RiskWorld belong to other modules
        pytest.skip(f"riskworld-random unavailable: {exc}")
    import json

    from tasks.train import train_learner_task

    kw = {
        "task": "riskworld-random",
        "base": "td3_bc",
        "steps": 40,
        "eval_every": 20,
        "eval_episodes": 1,
        "out": str(tmp_path),
        "learner_overrides": {"hidden_dim": 16},
    }
    (first,) = train_learner_task.fn(kw, [0], progress=False)
    assert first["resumed_from"] is None and first["evals"] == 2 and first["eta"] == 1.0
    saved = json.loads((Path(first["out"]) / "results.json").read_text())
    assert saved["final_score"] == first["final_score"] and len(saved["evals"]) == 2
    assert (Path(first["out"]) / "curve.csv").read_text().count("\n") == 3
    (again,) = train_learner_task.fn(kw, [0], progress=False)
    assert again["resumed_from"] == 40 and again["final_score"] == first["final_score"]
