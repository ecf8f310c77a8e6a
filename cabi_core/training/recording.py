"""One episode of a trained policy as a small animated GIF: what a score of 40 or 100 looks like.

MuJoCo renders off-screen through an OpenGL backend chosen by ``$MUJOCO_GL``. A machine without a
display has two: EGL (Mesa's software or a GPU driver) and OSMesa. :func:`headless_backend` picks
the first that opens a context, probed in a child process (a backend that fails can leave
PyOpenGL bound to its platform in the process that tried it), and fixes it for this process
before its first render. Where none works, :func:`check_recordable` says what to install, so a
cell asked to record is refused before it trains, never after.

The recorded episode is the final evaluation's first: the same reset seed
(:func:`cabi_core.training.evaluation.episode_seeds`) and the policy's RNG seeded alike. The
policy acts on one observation here and on a batch of them in the evaluation, so the two
trajectories agree up to the rounding of a batched matmul; both returns are kept side by side.

Frames are taken every ``every`` steps so an episode fits ``max_frames`` (a 1000-step Hopper
episode at 120 frames: every 9th step), played at the simulator's pace, and the GIF is thinned
further until it fits ``max_bytes``.
"""

from __future__ import annotations

import io
import math
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cabi_core.datasets.registry import get_spec
from cabi_core.envs import make_env

BACKENDS = ("egl", "osmesa")
FRAME_SIZE = 160
MAX_FRAMES = 120
MAX_BYTES = 2 * 1024 * 1024
MAX_FPS = 50.0

INSTALL_HINT = (
    "install Mesa's EGL (Debian: libegl1 libgl1-mesa-dri) or OSMesa (Debian: libosmesa6), "
    "or set MUJOCO_GL to a backend that works here"
)

_PROBE = (
    "import os, mujoco, importlib; "
    "ctx = importlib.import_module('mujoco.' + os.environ['MUJOCO_GL']).GLContext(16, 16); "
    "ctx.make_current(); ctx.free()"
)


class RecordingUnavailable(RuntimeError):
    """An episode cannot be recorded here: no headless OpenGL, or an environment without a renderer."""


@dataclass(frozen=True)
class Recording:
    gif: bytes
    frames: int
    every: int  # a frame every this many steps
    fps: float
    episode_return: float
    length: int
    reset_seed: int
    backend: str

    def summary(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "every": self.every,
            "fps": self.fps,
            "return": self.episode_return,
            "length": self.length,
            "reset_seed": self.reset_seed,
            "backend": self.backend,
            "bytes": len(self.gif),
        }


_chosen: str | None = None


def headless_backend() -> str:
    """The backend this process renders with: ``$MUJOCO_GL`` when it is set and works, else the
    first of :data:`BACKENDS` that opens a context in a probe; set in ``$MUJOCO_GL`` (and
    ``$PYOPENGL_PLATFORM``) for this process. :class:`RecordingUnavailable` when none works."""
    global _chosen
    if _chosen is not None:
        return _chosen
    asked = os.environ.get("MUJOCO_GL")
    tried: list[str] = []
    for backend in [asked] if asked else BACKENDS:
        problem = _probe(backend)
        if problem is None:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            _chosen = backend
            return backend
        tried.append(f"{backend}: {problem}")
    raise RecordingUnavailable(f"no headless OpenGL to record an episode with ({'; '.join(tried)}): {INSTALL_HINT}")


def _probe(backend: str) -> str | None:
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return "no context within 120 s"
    if done.returncode == 0:
        return None
    lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
    return lines[-1][:160] if lines else f"exit {done.returncode}"


def check_recordable(task: str) -> str:
    """Refuse a recording that cannot be made, before anything runs: the dataset's environment
    must be a MuJoCo one and this machine must render headless. Returns the backend."""
    spec = get_spec(task)
    if spec.domain == "toy":
        raise RecordingUnavailable(f"{spec.name} has no renderer: episodes are recorded for MuJoCo and Adroit cells")
    return headless_backend()


Policy = Callable[[np.ndarray], np.ndarray]


def record_episode(
    policy: Policy,
    task: str,
    reset_seed: int,
    policy_seed: int,
    *,
    size: int = FRAME_SIZE,
    max_frames: int = MAX_FRAMES,
    max_bytes: int = MAX_BYTES,
) -> Recording:
    """Run one episode of ``policy`` on ``task``'s environment from ``reset_seed`` (the policy's
    RNG seeded with ``policy_seed``, as the evaluation seeds it) and encode its frames."""
    backend = check_recordable(task)
    spec = get_spec(task)
    every = max(1, math.ceil(spec.horizon / max_frames))
    env = make_env(spec.name, render_mode="rgb_array", width=size, height=size)
    if spec.domain == "mujoco":
        follow_body(env)
    frames: list[np.ndarray] = []
    total, steps = 0.0, 0
    try:
        with torch.random.fork_rng(devices=[], device_type="cuda"):
            torch.manual_seed(policy_seed)
            obs, _ = env.reset(seed=reset_seed)
            frames.append(_frame(env))
            done = False
            while not done:
                action = np.asarray(policy(np.asarray(obs, np.float32)[None]))[0]
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                steps += 1
                done = bool(terminated or truncated) or steps >= spec.horizon
                if steps % every == 0 or done:
                    frames.append(_frame(env))
        dt = float(getattr(env.unwrapped, "dt", 0.01))
    finally:
        env.close()
    fps = min(MAX_FPS, 1.0 / (dt * every))
    gif, thinned = encode_gif(frames, fps, max_bytes)
    return Recording(gif, len(frames[::thinned]), every * thinned, fps / thinned, total, steps, reset_seed, backend)


def follow_body(env: Any) -> None:
    """Point the off-screen camera at the runner's torso and keep it there. Gymnasium's v4
    locomotion envs name a body to track in their camera settings but leave the camera free, so a
    hopper that hops away leaves a picture of the empty floor. Adroit's scenes stand still and
    keep their fixed camera."""
    import mujoco  # why: only a MuJoCo env's recording needs the camera types

    renderer = env.unwrapped.mujoco_renderer
    viewer = renderer._get_viewer("rgb_array")  # gymnasium 1.x: the viewer that render() draws with
    viewer.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    viewer.cam.trackbodyid = int((renderer.default_cam_config or {}).get("trackbodyid", 1))
    # camera_id -1 makes every render() set the camera free again; None leaves the camera as set
    renderer.camera_id = None


def _frame(env: Any) -> np.ndarray:
    """The env's current picture (``render_mode="rgb_array"``: an (H, W, 3) uint8 array)."""
    return np.asarray(env.render(), np.uint8)


def encode_gif(frames: list[np.ndarray], fps: float, max_bytes: int = MAX_BYTES) -> tuple[bytes, int]:
    """The frames as a looping GIF at ``fps``; every other frame dropped (the pace kept) until
    it fits ``max_bytes``. Returns the bytes and the thinning (1: every frame kept)."""
    from PIL import Image  # why: only a recording needs Pillow

    step = 1
    while True:
        kept = frames[::step]
        images = [Image.fromarray(np.ascontiguousarray(f)) for f in kept]
        buffer = io.BytesIO()
        images[0].save(
            buffer,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=max(20, round(1000 * step / fps)),
            loop=0,
            optimize=True,
        )
        data = buffer.getvalue()
        if len(data) <= max_bytes or len(kept) <= 2:
            return data, step
        step *= 2
