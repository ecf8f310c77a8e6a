"""`python -m flows.single` as a user runs it: bad input, missing data, the real door-human file,
and a SIGKILL at a random moment followed by a rerun that ends with the same result."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import CLI_TINY, REPO_ROOT, cli_env, last_json


def run_single(args: list[str], env: dict[str, str], timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "flows.single", *args],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--task", "hopper-mediocre"], "hopper-mediocre"),
        (["--task", "hopper-medium", "--k", "101"], "less than or equal to 100"),
        (["--task", "hopper-medium", "--eta", "0"], "greater than 0"),
        (["--task", "hopper-medium", "--eta", "1.2"], "less than or equal to 1"),
        (["--task", "hopper-medium", "--horizon", "0"], "greater than or equal to 1"),
        (["--task", "hopper-medium", "--method", "dreamer"], "unknown imagination method"),
        (["--task", "hopper-medium", "--set", "dynamics.epochs"], "SECTION.KEY=VALUE"),
        (["--task", "hopper-medium", "--set", "dynamics.epochs=-3"], "greater than or equal to 1"),
        (["--task", "../../etc"], "../../etc"),
        (["--task", "hopper-medium", "--seed", "9223372036854775808"], "at most 2147483647"),
        (["--task", "hopper-medium", "--seed", "1e20"], "must be an integer"),
        (["--task", "hopper-medium", "--eta", "nan"], "eta: Input should be a finite number"),
        (["--task", "hopper-medium", "--k", "nan"], "k: Input should be a finite number"),
        (["--task", "hopper-medium", "--set", "train.eta=NaN"], "Input should be a finite number"),
        (["--task", "hopper-medium", "--threads", "999"], "the cores this process may use"),
    ],
)
def test_bad_input_exits_2_with_the_problem_named(tmp_path, args, needle):
    out = run_single([*args, "--root", str(tmp_path / "root")], cli_env(tmp_path), timeout=60)
    assert out.returncode == 2, out.stderr
    assert needle in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "root").exists()  # nothing written


def test_an_unwritable_root_is_refused_before_anything_runs(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    out = run_single(
        ["--task", "riskworld-random", "--preset", "quick", "--root", str(blocker / "root")],
        cli_env(tmp_path),
        timeout=60,
    )
    assert out.returncode == 2 and "is not a writable folder" in out.stderr
    assert blocker.read_text() == "not a folder"


def test_missing_dataset_gives_the_data_layers_error(tmp_path):
    out = run_single(
        ["--task", "pen-human", "--preset", "quick", "--root", str(tmp_path / "root")], cli_env(tmp_path), timeout=60
    )
    assert out.returncode == 3
    assert "pen-human" in out.stderr and "not found" in out.stderr and "Tried" in out.stderr
    assert "cannot be rebuilt" in out.stderr
    assert "Traceback" not in out.stderr


def test_an_unreachable_prefect_server_is_one_line_not_a_minute_of_retries(tmp_path):
    import socket

    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = run_single(
        ["--task", "riskworld-random", "--preset", "quick", "--root", str(tmp_path / "root")],
        cli_env(tmp_path, f"http://127.0.0.1:{port}/api"),
        timeout=60,
    )
    assert out.returncode == 2
    assert f"error: PREFECT_API_URL=http://127.0.0.1:{port}/api does not answer" in out.stderr
    assert "Traceback" not in out.stderr


def test_without_prefect_api_url_the_cli_says_a_temporary_server_starts(tmp_path):
    out = subprocess.run(
        [sys.executable, "-c", "from flows.server import which_server; print(which_server())"],
        cwd=REPO_ROOT,
        env=cli_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.stdout.startswith("PREFECT_API_URL is not set: starting a temporary Prefect server"), out.stderr


@pytest.fixture(scope="module")
def api_url(prefect_harness) -> str:
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value()


def test_door_human_end_to_end(tmp_path, shared_dir, api_url):
    data = shared_dir / "data" / "d4rl"
    out = run_single(
        [
            "--task",
            "door-human",
            "--preset",
            "quick",
            "--dataset-dir",
            str(data),
            "--root",
            str(tmp_path / "root"),
            *CLI_TINY,
        ],
        cli_env(tmp_path, api_url),
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = last_json(out.stdout)
    assert result["task"] == "door-human" and result["base"] == "bcq" and result["method"] == "cabi"
    assert isinstance(result["score"], float)
    assert Path(result["store"]).is_dir()


def test_kill_9_at_a_random_moment_then_rerun_gives_the_same_result(tmp_path, api_url):
    args = ["--task", "riskworld-random", "--preset", "quick", *CLI_TINY]
    env = cli_env(tmp_path, api_url)
    reference = run_single([*args, "--root", str(tmp_path / "clean")], env)
    assert reference.returncode == 0, reference.stderr[-3000:]
    started = time.monotonic()
    victim = subprocess.Popen(
        [sys.executable, "-m", "flows.single", *args, "--root", str(tmp_path / "killed")],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    time.sleep(random.Random(os.getpid()).uniform(3.0, 15.0))
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait(timeout=30)
    killed_after = time.monotonic() - started
    rerun = run_single([*args, "--root", str(tmp_path / "killed")], env)
    assert rerun.returncode == 0, f"rerun after a kill at {killed_after:.1f} s failed:\n{rerun.stderr[-3000:]}"
    assert last_json(rerun.stdout)["score"] == pytest.approx(last_json(reference.stdout)["score"]), killed_after


def test_two_runs_of_the_same_cell_at_once_compute_each_stage_once(tmp_path, api_url):
    """Started together on one root: one computes each stage, the other waits and reuses it."""
    args = ["--task", "riskworld-random", "--preset", "quick", *CLI_TINY, "--root", str(tmp_path / "root")]
    env = cli_env(tmp_path, api_url)
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "flows.single", *args],
            cwd=REPO_ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=400) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    scores = [last_json(o[0])["score"] for o in outs]
    assert scores[0] == scores[1]
    logs = outs[0][1] + outs[1][1]
    # each fit ran in exactly one of the two processes (the other waited, then reused the group)
    assert logs.count("forward ensemble:") == 1 and logs.count("backward ensemble:") == 1, logs[-4000:]
    assert logs.count("imagined transitions") == 1 and logs.count("normalised score") == 1
    from cabi_core.storage import store

    root = store.open_root(last_json(outs[0][0])["store"], mode="r")
    for stage in ("dynamics-forward", "cvae-backward", "imagine", "train", "evaluate"):
        assert len(list(root[stage].group_keys())) == 1


@pytest.mark.parametrize(
    "damage, needle",
    [
        ("nan", "NaN/inf"),
        ("truncated", "truncated"),
        ("empty", "hdf5"),
        ("shape", "dim"),
        ("timeouts", "0 usable transitions"),
    ],
)
def test_a_bad_dataset_file_exits_3_naming_the_file_and_leaves_artefacts_alone(tmp_path, api_url, damage, needle):
    from tests.data_helpers import mujoco_v0_arrays, write_h5

    path = tmp_path / "hopper_medium.hdf5"
    arrays = mujoco_v0_arrays(obs_dim=11 if damage != "shape" else 9, act_dim=3)
    if damage == "nan":
        arrays["observations"][3, 1] = np.nan
    if damage == "timeouts":  # every row ends an episode by time: nothing has a next observation
        arrays["timeouts"][:] = True
        arrays["terminals"][:] = False
    write_h5(path, arrays)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    root = tmp_path / "root"
    keep = root / "hopper-medium" / "precious.txt"
    keep.parent.mkdir(parents=True)
    keep.write_text("an earlier artefact")
    out = run_single(
        ["--task", "hopper-medium", "--preset", "quick", "--dataset-file", str(path), "--root", str(root)],
        cli_env(tmp_path, api_url),
    )
    assert out.returncode == 3, out.stderr[-2000:]
    assert "error: " in out.stderr and str(path) in out.stderr and needle.lower() in out.stderr.lower(), out.stderr[
        -2000:
    ]
    assert "Traceback" not in out.stderr and "temporary server" not in out.stderr  # refused before any server
    assert keep.read_text() == "an earlier artefact"
    assert not (root / "hopper-medium" / "data.zarr").exists()  # no half-written dataset group


@pytest.mark.parametrize(
    "argv, code, words",
    [
        (
            ["-m", "flows.single", "--task", "riskworld-random", "--threads", "0"],
            2,
            "--threads: must be a positive integer",
        ),
        (["-m", "flows.single", "--task", "riskworld-random", "--seed", "-1"], 2, "--seed: must be 0 or more"),
        (
            ["-m", "flows.train", "--task", "hopper-expert", "--base", "td3_bc", "--seed", "0", "--threads", "x"],
            2,
            "--threads: must be an integer",
        ),
        (
            [
                "-m",
                "flows.train",
                "--task",
                "hopper-expert",
                "--base",
                "td3_bc",
                "--seed",
                "0",
                "--imagined",
                "no/such.zarr",
            ],
            3,
            "--imagined no/such.zarr: no such Zarr group",
        ),
        (["-m", "flows.riskworld", "--out", "/proc/no-such"], 2, "--out /proc/no-such is not a writable folder"),
        (["-m", "flows.single", "--task", "door-human", "--eta", "1.5"], 2, "error: eta: Input should be less than"),
        (["-m", "flows.train", "--task", "nope", "--base", "iql", "--seed", "0"], 2, "error: unknown dataset 'nope'"),
        (
            ["-m", "flows.train", "--task", "door-human", "--base", "iql", "--seed", "0", "--eta", "2"],
            2,
            "error: eta: Input should be less than or equal to 1",
        ),
        (["-m", "flows.rebuild", "--task", "hopper-medium"], 2, "error: hopper-medium needs --policy FILE"),
        (
            ["-m", "flows.rebuild", "--task", "hopper-medium", "--policy", "/no/such.npz"],
            2,
            "error: --policy /no/such.npz: no such file",
        ),
        (["-m", "flows.riskworld", "--out", "x", "--epochs", "0"], 2, "--epochs: must be a positive integer"),
        (["-m", "deployments.stack", "up", "--port", "99999"], 2, "--port: a TCP port is 0 to 65535"),
        (
            ["-m", "deployments.stack", "restart", "worker-0", "--state-dir", "/no/such/stack"],
            1,
            "error: no stack was started from /no/such/stack",
        ),
    ],
)
def test_bad_command_lines_are_one_line_before_anything_starts(argv, code, words, tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert done.returncode == code, done.stderr
    assert words in done.stderr and "Traceback" not in done.stderr


def test_a_dataset_file_that_is_a_folder_says_so(tmp_path):
    from cabi_core.datasets.errors import DatasetNotFoundError
    from cabi_core.datasets.locate import locate
    from cabi_core.datasets.registry import get_spec

    with pytest.raises(DatasetNotFoundError, match="is a folder, not a file"):
        locate(get_spec("door-human"), file=tmp_path, download=False)


@pytest.mark.parametrize(
    "module, args, needle",
    [
        ("flows.train", ["--task", "hopper-medium", "--seed", "2147483648"], "at most 2147483647"),
        ("flows.train", ["--task", "hopper-medium", "--seed", "0", "--threads", "999"], "cores this process may use"),
        ("flows.rebuild", ["--task", "hopper-random", "--seed", "2147483648"], "at most 2147483647"),
        ("flows.riskworld", ["--seed", "2147483648"], "at most 2147483647"),
        ("flows.riskworld", ["--threads", "999"], "cores this process may use"),
    ],
)
def test_the_other_commands_bound_seeds_and_threads_where_they_parse_them(module, args, needle, capsys):
    import importlib

    with pytest.raises(SystemExit) as exc:
        importlib.import_module(module).main(args)
    assert exc.value.code == 2 and needle in capsys.readouterr().err
