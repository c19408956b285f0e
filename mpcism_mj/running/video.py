"""The run as a video: MuJoCo's offscreen renderer replaying the trace, with the reference.

``write(folder, stack, result)`` replays the trace's joint positions at ``video.fps`` frames
per second (30 by default, at most ``config.MAX_FPS``; frame k shows the sample nearest to
t = k / fps), each frame streamed to the encoder as it is rendered, through
``mujoco.Renderer`` at ``video.width`` x ``video.height`` (1280 x 720 by default) and writes
``video.mp4`` (imageio with imageio-ffmpeg, H.264, the controller's name as its title) or
``filmstrip.png`` (eight frames side by side, with their times, under the controller's name).
Each MP4 frame has the controller file's name burned in at its top left and t at its top
right (``running/frame_text.py``). The scene stands before a light wall facing the camera
(MuJoCo clears to black; a skybox would cost a software renderer most of its frame). The
reference is drawn as a ghost: the same model posed at q_ref(t) (``mjv_addGeoms`` on a second
MjData), bright magenta, thicker, with a sphere at its tip site, and pushed back along the
camera's rays: on the same pixels at the same apparent size but behind the arm, so the arm
keeps its own colours and the ghost shows as a rim around it when it tracks and on its own
where it does not. The plant's model is rendered as it is (a payload has no geometry of its
own). From 720 px high the renderer does not multisample (``SAMPLES_OFF_FROM``).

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
from typing import TYPE_CHECKING

import numpy as np

from mpcism_mj._mujoco import GL_ERROR, mujoco
from mpcism_mj.running.frame_text import FrameText
from mpcism_mj.running.loop import Result
from mpcism_mj.running.stack import Stack

if TYPE_CHECKING:
    from matplotlib.figure import Figure

GHOST_RGBA = (1.0, 0.1, 0.75, 0.6)  # the reference arm: bright, half-translucent magenta ...
GHOST_SCALE = 1.8  # ... thicker ...
GHOST_BEHIND = 0.15  # ... and this far behind the arm [model extents], along the camera's rays
MARKER_RGBA = (0.75, 0.0, 0.55, 1.0)
MARKER_RADIUS = 0.045  # [m]: wider than the arm's tip, so that its rim shows around it
BACKDROP_RGBA = (0.9, 0.92, 0.95, 1.0)  # a light grey-blue wall behind the scene ...
BACKDROP_EMISSION = 0.45  # ... lit mostly by itself, so that it stays light across the frame
FILMSTRIP_FRAMES = 8
SAMPLES_OFF_FROM = 720  # [px] frame height from which the renderer does not multisample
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
    name = stack.config.name  # a config.toml's own name would be 'config' in the child
    env = dict(os.environ)
    if not env.get("MUJOCO_GL") and not env.get("DISPLAY"):
        env["MUJOCO_GL"] = "egl"  # headless: offscreen through EGL (Mesa or a GPU)
    with tempfile.TemporaryDirectory(prefix="mpcism-video-") as tmp:
        given = Path(tmp)
        (given / "config.toml").write_text(tomli_w.dumps(resolved))
        np.savez(given / "trace.npz", **result.trace)
        try:
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "mpcism_mj.running.video",
                    str(given),
                    str(folder),
                    kind,
                    name,
                ],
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
    name = stack.config.name
    try:
        if kind == "mp4":
            # one frame at a time into the encoder: a long run at a high fps is many frames
            frames = (renderer.frame(result, t) for t in times)
            return _write_mp4(folder / "video.mp4", frames, cfg.fps, name)
        # the filmstrip's panels are small: their titles carry t, the figure's the name
        frames = [renderer.frame(result, t, stamp=False) for t in times]
        return _write_filmstrip(folder / "filmstrip.png", frames, times, name)
    finally:
        renderer.close()


def _child(given: Path, folder: Path, kind: str, name: str) -> int:
    """``python -m mpcism_mj.running.video GIVEN FOLDER KIND NAME``: rebuild the stack from
    the resolved configuration in GIVEN under the controller file's NAME (loaded from
    GIVEN/config.toml it would be 'config'), replay its trace, write into FOLDER."""
    import dataclasses

    from mpcism_mj.config import load
    from mpcism_mj.running.build import build

    stack = build(dataclasses.replace(load(str(given / "config.toml")), name=name))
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
    """Renders the plant at a trace sample on a light backdrop, with the reference ghost and
    tip marker behind it, the controller's name and the time stamp.

    Raises whatever ``mujoco.Renderer`` raises when no OpenGL context can be made.
    """

    def __init__(self, stack: Stack, width: int, height: int) -> None:
        model = copy.deepcopy(stack.plant.model)
        width, height = 2 * (width // 2), 2 * (height // 2)  # H.264 wants even sizes
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        if height >= SAMPLES_OFF_FROM:
            # 4x multisampling triples a software-rendered 720p frame (35 against 12 ms with
            # llvmpipe); at this size the edges' steps are a pixel and H.264 softens them
            model.vis.quality.offsamples = 0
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
        self.text = FrameText(height)
        self.title = f"{stack.config.name}: plant (solid), reference (magenta, behind)"

    def frame(self, result: Result, t: float, stamp: bool = True) -> np.ndarray:
        """The image (height, width, 3) uint8 of the sample nearest to t [s]; with ``stamp``
        the controller's name (top left) and t (top right) burned in."""
        x = result.trace["x"]
        i = min(round(t / self.dt), len(x) - 1)
        self.data.qpos[:] = x[i, : self.nq]
        mujoco.mj_forward(self.model, self.data)
        r = self.renderer
        r.update_scene(self.data, camera=self.camera, scene_option=self.option)
        eye, forward, up = _eye(r.scene)
        if self.reference is not None:
            q_ref = self.reference.states(np.array([i * self.dt]))[0, : self.nq]
            self._ghost(r.scene, q_ref, eye, forward)
        self._backdrop(r.scene, eye, forward, up)
        image = r.render().copy()
        if stamp:
            self.text.burn(image, self.title, "top left")
            self.text.burn(image, f"t = {i * self.dt:5.2f} s", "top right")
        return image

    def _ghost(
        self, scene: mujoco.MjvScene, q_ref: np.ndarray, eye: np.ndarray, forward: np.ndarray
    ) -> None:
        """The model posed at q_ref, thicker, pushed back along the camera's rays by
        GHOST_BEHIND model extents: it lands on the same pixels at the same apparent size
        (position and size scaled by the depth ratio), but behind the arm, so the arm keeps
        its colours and the ghost shows as a rim around it, or on its own where the arm is
        not. A mesh keeps its depth (its size does not scale it): translucent over the arm."""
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
        push = GHOST_BEHIND * float(self.model.stat.extent)
        for g in range(start, scene.ngeom):
            geom = scene.geoms[g]
            ray = geom.pos - eye
            depth = float(ray @ forward)
            if geom.type != mujoco.mjtGeom.mjGEOM_MESH and depth > 0.0:
                k = (depth + push) / depth
                geom.pos[:] = eye + k * ray
                geom.size[:] *= k

    def _backdrop(
        self, scene: mujoco.MjvScene, eye: np.ndarray, forward: np.ndarray, up: np.ndarray
    ) -> None:
        """A light wall facing the camera behind the whole model (MuJoCo clears to black and
        a skybox costs a software renderer most of its frame): a thin box, self-lit."""
        if scene.ngeom >= scene.maxgeom:
            return
        stat = self.model.stat
        depth = float((np.asarray(stat.center) - eye) @ forward) + 2.0 * float(stat.extent)
        right = np.cross(forward, up)
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom],
            int(mujoco.mjtGeom.mjGEOM_BOX),
            np.array([2.0 * depth, 2.0 * depth, 0.01 * depth]),
            eye + depth * forward,
            np.column_stack([right, up, -forward]).ravel(),
            np.array(BACKDROP_RGBA, dtype=np.float32),
        )
        wall = scene.geoms[scene.ngeom]
        wall.emission = BACKDROP_EMISSION
        wall.specular = 0.0
        wall.segid = -1
        scene.ngeom += 1

    def close(self) -> None:
        self.renderer.close()


def _eye(scene: mujoco.MjvScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera's position [m], unit forward and up directions in the world frame."""
    cam = scene.camera[0]
    forward = np.asarray(cam.forward, dtype=float)
    up = np.asarray(cam.up, dtype=float)
    return np.asarray(cam.pos, dtype=float), forward / np.linalg.norm(forward), up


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


def _write_mp4(path: Path, frames: Iterable[np.ndarray], fps: float, title: str) -> Path:
    """H.264 through imageio-ffmpeg's writer, each frame appended as it comes (none kept);
    ``title`` in the file's metadata."""
    import imageio.v2 as imageio

    with imageio.get_writer(
        path,
        fps=fps,
        codec="libx264",
        quality=7,
        macro_block_size=2,
        ffmpeg_log_level="error",
        output_params=["-metadata", f"title={title}"],
    ) as writer:
        for frame in frames:
            writer.append_data(frame)
    return path


def filmstrip_figure(frames: list[np.ndarray], times: np.ndarray, title: str) -> Figure:
    """The frames side by side, each titled with its t, under the controller's name."""
    from mpcism_mj.running.plots import plt  # the package's headless (Agg) pyplot

    h, w = frames[0].shape[:2]
    fig, axes = plt.subplots(1, len(frames), figsize=(1.6 * len(frames), 1.6 * h / w + 0.5))
    for ax, frame, t in zip(np.atleast_1d(axes), frames, times, strict=True):
        ax.imshow(frame)
        ax.set_title(f"t = {t:.2f} s", fontsize=7)
        ax.axis("off")
    fig.suptitle(f"{title}: plant (solid), reference (magenta, behind)", fontsize=8)
    return fig


def _write_filmstrip(path: Path, frames: list[np.ndarray], times: np.ndarray, title: str) -> Path:
    from mpcism_mj.running.plots import plt

    fig = filmstrip_figure(frames, times, title)
    try:
        fig.savefig(path, dpi=150, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


__all__ = ["FrameRenderer", "write"]


if __name__ == "__main__":
    sys.exit(_child(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4]))
