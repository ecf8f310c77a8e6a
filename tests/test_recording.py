"""A recorded episode: real frames rendered headless, a GIF that decodes to them within its size
bound, the evaluation's own episode replayed, and a refusal before anything runs where nothing
can be rendered."""

from __future__ import annotations

import io
import re
import subprocess
import sys

import numpy as np
import pytest
import zarr
from PIL import Image

from cabi_core.envs import make_env
from cabi_core.training import recording
from cabi_core.training.evaluation import episode_seeds, evaluate
from cabi_core.training.recording import RecordingUnavailable, check_recordable, encode_gif, record_episode
from tests.helpers import CLI_TINY, REPO_ROOT, cli_env


def still(obs: np.ndarray) -> np.ndarray:
    return np.zeros((len(obs), 28), np.float32)


def test_a_short_episode_is_recorded_as_a_gif_of_its_frames():
    seed = 11
    rec = record_episode(still, "door-human", episode_seeds(seed, 1)[0], seed, size=64, max_frames=8)
    gif = Image.open(io.BytesIO(rec.gif))
    assert gif.format == "GIF" and gif.size == (64, 64)
    assert gif.n_frames == rec.frames == 9  # the reset's frame and one every 25 of door's 200 steps
    assert rec.every == 25 and rec.length == 200 and 0 < len(rec.gif) <= recording.MAX_BYTES
    gif.seek(4)
    frame = np.asarray(gif.convert("RGB"))
    assert frame.std() > 10  # a scene, not a blank buffer
    # the evaluation's first episode: the same reset seed, the same return
    evaluated = evaluate(still, lambda: make_env("door-human"), episodes=3, seed=seed)
    assert rec.episode_return == pytest.approx(evaluated.returns[0], rel=1e-6)


def _body_pixels(frame: np.ndarray) -> int:
    """Pixels of the runner's brown limbs: red well above green and blue (the floor is a grey-green check)."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((r > g + 40) & (r > b + 40)).sum())


@pytest.mark.parametrize("follow", [False, True])
def test_the_camera_follows_a_runner_that_moves_away(follow):
    """A hopper 6 m down the track is out of the free camera's picture and in the tracking one's."""
    recording.headless_backend()  # as record_episode does: the OpenGL backend before the first render
    env = make_env("hopper-medium", render_mode="rgb_array", width=96, height=96)
    try:
        env.reset(seed=0)
        if follow:
            recording.follow_body(env)
        sim = env.unwrapped
        seen = []
        for x in (0.0, 6.0):
            qpos = sim.data.qpos.copy()
            qpos[0] = x
            sim.set_state(qpos, sim.data.qvel)
            seen.append(_body_pixels(np.asarray(env.render())))
    finally:
        env.close()
    assert seen[0] > 20
    assert (seen[1] > 20) == follow


def test_frames_are_thinned_until_the_gif_fits_its_bound():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (48, 48, 3), dtype=np.uint8) for _ in range(16)]  # noise barely compresses
    whole, step = encode_gif(frames, fps=20, max_bytes=10**7)
    assert step == 1 and Image.open(io.BytesIO(whole)).n_frames == 16
    thinned, step = encode_gif(frames, fps=20, max_bytes=len(whole) // 3)
    assert step == 4 and len(thinned) <= len(whole) // 3 and Image.open(io.BytesIO(thinned)).n_frames == 4


def test_an_environment_without_a_renderer_is_refused():
    with pytest.raises(RecordingUnavailable, match="riskworld-random has no renderer"):
        check_recordable("riskworld-random")


def test_a_backend_that_does_not_work_is_refused_with_what_to_install(monkeypatch):
    monkeypatch.setattr(recording, "_chosen", None)
    monkeypatch.setenv("MUJOCO_GL", "osmesa-not-a-backend")
    with pytest.raises(RecordingUnavailable) as err:
        recording.headless_backend()
    assert "osmesa-not-a-backend" in str(err.value) and "libegl1" in str(err.value)


def test_a_cell_that_cannot_record_is_refused_before_anything_is_written(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "flows.single",
            "--task",
            "riskworld-random",
            "--record-episode",
            "--root",
            str(tmp_path),
        ],
        cwd=REPO_ROOT,
        env=cli_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "has no renderer" in out.stderr and "Traceback" not in out.stderr
    assert not any(tmp_path.glob("riskworld-random*"))


@pytest.mark.slow  # minutes: a grid or a cell end to end
def test_a_cell_records_its_episode_shows_it_and_reuses_it(tmp_path, shared_dir):
    data = shared_dir / "data" / "d4rl"
    if not (data / "door-v0_demos_clipped.hdf5").is_file():
        pytest.skip("door-human file not in shared data")
    root = tmp_path / "root"
    args = ["--task", "door-human", "--base", "iql", "--method", "none", "--preset", "quick", *CLI_TINY]
    args += ["--set", "train.final_eval_episodes=3", "--dataset-dir", str(data), "--root", str(root)]
    command = [sys.executable, "-m", "flows.single", *args, "--record-episode"]
    first = subprocess.run(command, cwd=REPO_ROOT, env=cli_env(tmp_path), capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    cell = zarr.open_group(str(root / "door-human" / "seed0.zarr"), mode="r")
    ((_, result),) = cell["results"].groups()
    summary = result.attrs["summary"]
    episode = cell[summary["episode_group"]]
    said = episode.attrs["summary"]
    evaluated = cell[summary["evaluate_group"]]
    assert said["return"] == pytest.approx(float(evaluated["returns"][0]), rel=1e-5)
    gif = Image.open(io.BytesIO(np.asarray(episode["gif"][...]).tobytes()))
    assert gif.n_frames == said["frames"] and gif.size == (recording.FRAME_SIZE,) * 2
    token = episode.attrs["token"]

    from cabi_core.pipeline.config import CellConfig
    from cabi_core.reporting.cell_page import cell_page

    page = cell_page(CellConfig.model_validate(result.attrs["cell"]), dict(summary))
    assert "data:image/gif;base64," in page and "The final evaluation's first episode" in page

    again = subprocess.run(command, cwd=REPO_ROOT, env=cli_env(tmp_path), capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and re.search(r"record-episode-\w+' - Finished in state Cached", again.stderr)
    assert zarr.open_group(str(root / "door-human" / "seed0.zarr"), mode="r")[episode.path].attrs["token"] == token

    from flows.report import main as report

    assert report(["--root", str(root), "--out", str(tmp_path / "report")]) == 0
    gifs = list((tmp_path / "report" / "episodes").glob("*.gif"))
    assert len(gifs) == 1 and gifs[0].read_bytes() == np.asarray(episode["gif"][...]).tobytes()
    assert gifs[0].name in (tmp_path / "report" / "episodes" / "episodes.md").read_text()
