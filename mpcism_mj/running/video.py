"""The run as a video: MuJoCo's offscreen renderer replaying the trace, with the reference.

``write(folder, stack, result)`` replays the trace's joint positions at ``video.fps`` frames
per second (30 by default, at most ``config.MAX_FPS``; frame k shows the sample nearest to
t = k / fps), each frame streamed to the encoder as it is rendered, through
``mujoco.Renderer`` and writes ``video.mp4`` (imageio with imageio-ffmpeg, H.264) or
``filmstrip.png`` (eight frames side by side, with their times). The reference is drawn as a
ghost: the same model posed at q_ref(t), added to the scene translucent
(``mjv_addGeoms`` on a second MjData), and a sphere at its tip site. The plant's model is
rendered as it is (a payload has no geometry of its own).

``video.kind``: 'mp4', 'filmstrip', 'none', or 'auto' (default): for a run with an inner loop
(a manipulator) an MP4 if imageio-ffmpeg is installed, else a filmstrip; nothing otherwise.
Without an OpenGL context (no display, ``MUJOCO_GL`` unset or unusable, or a value MuJoCo
refuses at import: ``mpcism_mj._mujoco``) one line on stderr says so and nothing is written
(``None``): the rest of the run folder does not depend on it.
Offscreen rendering on a headless machine: ``MUJOCO_GL=egl`` (GPU or Mesa) or ``osmesa``.

The rendering runs in a child process (``python -m mpcism_mj.running.video``), given the
resolved configuration and the trace: a GL backend that cannot start may abort its process
(GLFW without a display does), which must not take the run with it, and MuJoCo picks its GL
backend when it is imported, so the child can get ``MUJOCO_GL=egl`` on a headless machine
without changing this process.
"""

from __future__ import annotations

import copy
import importlib.util
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mpcism_mj._mujoco import GL_ERROR, mujoco
from mpcism_mj.running.loop import Result
from mpcism_mj.running.stack import Stack

GHOST_RGBA = (0.75, 0.45, 1.0, 0.35)  # the reference arm: translucent purple ...
GHOST_SCALE = 1.6  # ... and thicker, so that it shows around the arm when it is on it
MARKER_RGBA = (0.55, 0.25, 0.85, 0.8)
MARKER_RADIUS = 0.03  # [m]
FILMSTRIP_FRAMES = 8
TIP_SITE = "tip"


def _has_ffmpeg() -> bool:
    return all(importlib.util.find_spec(name) for name in ("imageio", "imageio_ffmpeg"))


def _kind(stack: Stack) -> str:
    kind = stack.config.video.kind
    if kind != "auto":
        return kind
    from mpcism_mj.control.inner_loop import InverseDynamicsLoop

    if not isinstance(stack.controller, InverseDynamicsLoop):
        return "none"
    return "mp4" if _has_ffmpeg() else "filmstrip"


def _say(text: str) -> None:
    print(f"video: {text}", file=sys.stderr)


def write(folder: Path, stack: Stack, result: Result) -> Path | None:
    """Write the run's video (or filmstrip) into ``folder``; its path, or None when none is
    due (``video.kind``), the trace is empty, or no OpenGL context can be made."""
    kind = _kind(stack)
    if kind == "none" or result.samples < 1:
        return None
    if GL_ERROR is not None:  # MuJoCo refused MUJOCO_GL at import (mpcism_mj._mujoco)
        _say(
            f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} is unusable ({GL_ERROR}); no video "
            f"written (MUJOCO_GL=egl or osmesa renders offscreen)"
        )
        return None
    if kind == "mp4" and not _has_ffmpeg():
        _say("video.kind = 'mp4' needs imageio and imageio-ffmpeg; writing a filmstrip instead")
        kind = "filmstrip"
    import tomli_w

    resolved = stack.config.to_dict()
    resolved["plant"]["model"] = str(stack.model_path)
    env = dict(os.environ)
    if not env.get("MUJOCO_GL") and not env.get("DISPLAY"):
        env["MUJOCO_GL"] = "egl"  # headless: offscreen through EGL (Mesa or a GPU)
    with tempfile.TemporaryDirectory(prefix="mpcism-video-") as tmp:
        given = Path(tmp)
        (given / "config.toml").write_text(tomli_w.dumps(resolved))
        np.savez(given / "trace.npz", **result.trace)
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "mpcism_mj.running.video", str(given), str(folder), kind],
                env=env,
                capture_output=True,
                text=True,
                timeout=900,
                check=False,
            )
        except subprocess.TimeoutExpired:
            _say("the renderer did not finish in 900 s; no video written")
            return None
    path = folder / ("video.mp4" if kind == "mp4" else "filmstrip.png")
    if proc.returncode != 0 or not path.is_file():
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        reason = lines[-1].strip()[:120] if lines else f"exit status {proc.returncode}"
        _say(
            f"no OpenGL context for MuJoCo's renderer ({reason}); no video written "
            f"(MUJOCO_GL=egl or osmesa renders offscreen)"
        )
        path.unlink(missing_ok=True)
        return None
    return path


def render(folder: Path, stack: Stack, result: Result, kind: str) -> Path:
    """In this process: the frames and the file (raises if no GL context can be made)."""
    cfg = stack.config.video
    times = _frame_times(result, cfg.fps if kind == "mp4" else None)
    renderer = FrameRenderer(stack, cfg.width, cfg.height)
    try:
        # one frame at a time into the encoder: a long run at a high fps is many frames
        frames = (renderer.frame(result, t) for t in times)
        if kind == "mp4":
            return _write_mp4(folder / "video.mp4", frames, cfg.fps)
        return _write_filmstrip(folder / "filmstrip.png", list(frames), times, stack.config.name)
    finally:
        renderer.close()


def _child(given: Path, folder: Path, kind: str) -> int:
    """``python -m mpcism_mj.running.video GIVEN FOLDER KIND``: rebuild the stack from the
    resolved configuration in GIVEN, replay its trace, write into FOLDER."""
    from mpcism_mj.config import load
    from mpcism_mj.running.build import build

    stack = build(load(str(given / "config.toml")))
    with np.load(given / "trace.npz") as stored:
        trace = {key: stored[key] for key in stored.files}
    rows = len(trace["t"])
    result = Result(
        trace=trace,
        counters={},
        solve_us=np.zeros(0),
        wall_s=0.0,
        sim_s=(rows - 1) * stack.schedule.dt,
        samples=rows,
    )
    render(folder, stack, result, kind)
    return 0


def _frame_times(result: Result, fps: float | None) -> np.ndarray:
    """Frame times [s]: every 1/fps over the run, or FILMSTRIP_FRAMES spread over it."""
    end = result.sim_s
    if fps is None:
        return np.linspace(0.0, end, FILMSTRIP_FRAMES)
    return np.arange(int(np.floor(end * fps + 1e-9)) + 1) / fps


class FrameRenderer:
    """Renders the plant at a trace sample with the reference ghost and tip marker.

    Raises whatever ``mujoco.Renderer`` raises when no OpenGL context can be made.
    """

    def __init__(self, stack: Stack, width: int, height: int) -> None:
        model = copy.deepcopy(stack.plant.model)
        width, height = 2 * (width // 2), 2 * (height // 2)  # H.264 wants even sizes
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        self.model = model
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        # Shadows, reflections and the skybox cost most of a software-rendered frame (40 ms
        # against 9 ms at 480 x 360 with llvmpipe) and show nothing about the motion.
        for flag in (
            mujoco.mjtRndFlag.mjRND_SHADOW,
            mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX,
        ):
            self.renderer.scene.flags[flag] = 0
        self.data = mujoco.MjData(model)
        self.ghost = mujoco.MjData(model)
        self.option = mujoco.MjvOption()
        self.perturb = mujoco.MjvPerturb()
        self.camera = _camera(model, self.data)
        self.nq = model.nq
        self.tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TIP_SITE)
        self.reference = None if stack.reference.is_zero else stack.reference
        self.dt = stack.schedule.dt

    def frame(self, result: Result, t: float) -> np.ndarray:
        """The image (height, width, 3) uint8 of the sample nearest to t [s]."""
        x = result.trace["x"]
        i = min(round(t / self.dt), len(x) - 1)
        self.data.qpos[:] = x[i, : self.nq]
        mujoco.mj_forward(self.model, self.data)
        r = self.renderer
        r.update_scene(self.data, camera=self.camera, scene_option=self.option)
        if self.reference is not None:
            self._ghost(r.scene, self.reference.states(np.array([i * self.dt]))[0, : self.nq])
        return r.render().copy()

    def _ghost(self, scene: mujoco.MjvScene, q_ref: np.ndarray) -> None:
        self.ghost.qpos[:] = q_ref
        mujoco.mj_forward(self.model, self.ghost)
        start = scene.ngeom
        mujoco.mjv_addGeoms(
            self.model, self.ghost, self.option, self.perturb, mujoco.mjtCatBit.mjCAT_DYNAMIC, scene
        )
        for g in range(start, scene.ngeom):
            geom = scene.geoms[g]
            geom.rgba[:] = GHOST_RGBA
            if geom.type == mujoco.mjtGeom.mjGEOM_CAPSULE:  # size = (radius, radius, half length)
                geom.size[:2] *= GHOST_SCALE
        if self.tip >= 0 and scene.ngeom < scene.maxgeom:
            mujoco.mjv_initGeom(
                scene.geoms[scene.ngeom],
                int(mujoco.mjtGeom.mjGEOM_SPHERE),
                np.full(3, MARKER_RADIUS),
                self.ghost.site_xpos[self.tip],
                np.eye(3).ravel(),
                np.array(MARKER_RGBA, dtype=np.float32),
            )
            scene.ngeom += 1

    def close(self) -> None:
        self.renderer.close()


def _camera(model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjvCamera:
    """The model's camera named ``video`` if it has one (models/panda.xml); else a fixed
    camera on the x-z plane (the planar arms' plane) from -y, the whole reach in view."""
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    own = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "video")
    if own >= 0:
        camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        camera.fixedcamid = own
        return camera
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    reach = float(model.stat.extent)
    camera.lookat[:] = [0.0, 0.0, -0.1]
    camera.distance = 1.7 * reach
    camera.azimuth = 90.0
    camera.elevation = 0.0
    return camera


def _write_mp4(path: Path, frames: Iterable[np.ndarray], fps: float) -> Path:
    """H.264 through imageio-ffmpeg's writer, each frame appended as it comes (none kept)."""
    import imageio.v2 as imageio

    with imageio.get_writer(
        path, fps=fps, codec="libx264", quality=7, macro_block_size=2, ffmpeg_log_level="error"
    ) as writer:
        for frame in frames:
            writer.append_data(frame)
    return path


def _write_filmstrip(path: Path, frames: list[np.ndarray], times: np.ndarray, title: str) -> Path:
    from mpcism_mj.running.plots import plt  # the package's headless (Agg) pyplot

    h, w = frames[0].shape[:2]
    fig, axes = plt.subplots(1, len(frames), figsize=(1.6 * len(frames), 1.6 * h / w + 0.5))
    for ax, frame, t in zip(np.atleast_1d(axes), frames, times, strict=True):
        ax.imshow(frame)
        ax.set_title(f"t = {t:.2f} s", fontsize=7)
        ax.axis("off")
    fig.suptitle(f"{title}: plant (solid), reference (ghost)", fontsize=8)
    fig.savefig(path, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return path


__all__ = ["FrameRenderer", "write"]


if __name__ == "__main__":
    sys.exit(_child(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]))
