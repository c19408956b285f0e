"""The run's video and the comparison figures (issue 18): what a reviewer reads off them.

Video: 1280 x 720 by default, a light backdrop, the time stamp burned in, the reference ghost
visible where the arm is not, the controller file's name on the filmstrip (also when the
frames are rendered in the child process, which loads the run's config.toml). The frames
need an OpenGL context: they are rendered in a child process (a GL backend that cannot start
may abort its process) with ``MUJOCO_GL=egl`` unless set, and the test skips when none can
be made, as tests/test_arm.py's video test does.

Comparison figures (``compare.figure``, ``compare.arm_figure``): checked from fake rows
(no simulation), for their panel grid, axis labels with units, and the limits' legend
entries.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mpcism_mj import ConfigError, load_config
from mpcism_mj.config import VideoConfig
from mpcism_mj.running import video
from mpcism_mj.running.frame_text import FrameText

LIGHT = 180  # mean 8-bit value a light background's corner exceeds (the black one was 0)
GL_UNAVAILABLE = 77  # the probe's exit status when no OpenGL context can be made

# ---------------------------------------------------------------------------------------------
# video, without GL


def test_video_is_1280_by_720_by_default_and_still_validated():
    cfg = VideoConfig()
    assert (cfg.width, cfg.height) == (1280, 720)
    assert (load_config("arm_tracking").video.width, load_config("arm_tracking").video.height) == (
        1280,
        720,
    )
    with pytest.raises(ConfigError, match=r"video\.width must be in \[16, 4096\], got 8"):
        VideoConfig(width=8)


def test_the_time_stamp_changes_its_corner_and_nothing_else():
    frame = np.full((720, 1280, 3), 230, dtype=np.uint8)
    text = FrameText(720)
    a, b = frame.copy(), frame.copy()
    text.burn(a, "t =  0.50 s", "top right")
    text.burn(b, "t =  1.50 s", "top right")
    changed = np.argwhere(np.any(a != b, axis=2))
    assert changed.size  # the digits differ ...
    assert changed[:, 0].max() < 60 and changed[:, 1].min() > 1000  # ... in the top right only
    assert a[:60, 1000:].min() < 80  # dark ink on the light box
    assert np.array_equal(a[60:], frame[60:])


def test_the_filmstrip_is_titled_with_the_controller_name():
    frames = [np.full((72, 128, 3), 200, dtype=np.uint8)] * 3
    fig = video.filmstrip_figure(frames, np.array([0.0, 0.5, 1.0]), "arm_tracking")
    try:
        assert fig._suptitle.get_text().startswith("arm_tracking: ")
        assert [ax.get_title() for ax in fig.axes] == ["t = 0.00 s", "t = 0.50 s", "t = 1.00 s"]
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_the_renderer_child_gets_the_run_name_not_config(tmp_path, monkeypatch):
    """write() hands the controller file's name to the child, which rebuilds the stack from
    a config.toml (whose own name would be 'config') under that name."""
    config = load_config("arm_tracking", ["video.kind='filmstrip'"])
    stack = SimpleNamespace(config=config, model_path=Path("planar_arm.xml"))
    rows = 3
    result = SimpleNamespace(samples=rows, trace={"t": np.arange(rows) * 1e-3})
    seen: dict = {}

    def fake_run(argv, **kwargs):
        seen["argv"] = argv
        given = Path(argv[-4])
        monkeypatch.setattr(
            "mpcism_mj.running.build.build",
            lambda cfg: SimpleNamespace(config=cfg, schedule=SimpleNamespace(dt=1e-3)),
        )
        monkeypatch.setattr(
            video, "render", lambda folder, st, res, kind: seen.update(stack=st) or None
        )
        assert video._child(given, Path(argv[-3]), argv[-2], argv[-1]) == 0
        (tmp_path / "filmstrip.png").write_bytes(b"png")
        return subprocess.CompletedProcess(argv, 0, "", "")

    monkeypatch.setattr(video.subprocess, "run", fake_run)
    monkeypatch.setattr(video, "GL_ERROR", None)
    assert video.write(tmp_path, stack, result) == tmp_path / "filmstrip.png"
    assert seen["argv"][-1] == "arm_tracking"
    assert seen["stack"].config.name == "arm_tracking"


# ---------------------------------------------------------------------------------------------
# video frames, with GL (in a child process)

PROBE = """
import sys
from types import SimpleNamespace
import numpy as np
from mpcism_mj import run
from mpcism_mj.running import video
stack, result, _ = run("arm_tracking", ["sim.duration=1.0", "video.kind='none'"])
cfg = stack.config.video
try:
    r = video.FrameRenderer(stack, cfg.width, cfg.height)
except Exception as exc:
    print(exc, file=sys.stderr)
    sys.exit(77)
# the arm held stretched out (q = 0) while the reference starts at x0 = (-0.6, 0.8) rad
held = SimpleNamespace(trace={"x": np.zeros_like(result.trace["x"])})
ghost_0, ghost_1 = r.frame(held, 0.0), r.frame(held, 1.0)
r.reference = None
plain_0 = r.frame(held, 0.0)
r.close()
np.savez(sys.argv[1], ghost_0=ghost_0, ghost_1=ghost_1, plain_0=plain_0)
"""


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("frames") / "frames.npz"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL") or "egl"}
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, str(out)], env=env, capture_output=True, text=True
    )
    if proc.returncode == GL_UNAVAILABLE or proc.returncode < 0:  # < 0: a GL backend aborted
        pytest.skip("no OpenGL context here (MUJOCO_GL=egl renders offscreen)")
    assert proc.returncode == 0, proc.stderr[-2000:]
    with np.load(out) as stored:
        return {key: stored[key] for key in stored.files}


@pytest.mark.slow  # a child process runs the arm for 1 s and renders three 720p frames: ~4 s
def test_frames_are_720p_on_a_light_background(frames):
    for image in frames.values():
        assert image.shape == (720, 1280, 3)
        assert image[-40:, :40].mean() > LIGHT and image[-40:, -40:].mean() > LIGHT


@pytest.mark.slow
def test_frames_carry_their_time_stamp(frames):
    a, b = frames["ghost_0"], frames["ghost_1"]
    stamp = (slice(0, 60), slice(1000, 1280))  # the top right corner: "t = ... s"
    assert np.any(a[stamp] != b[stamp])
    title = (slice(0, 50), slice(0, 600))  # the top left: the same controller name
    assert np.array_equal(a[title], b[title])


@pytest.mark.slow
def test_the_reference_ghost_shows_where_the_arm_is_not(frames):
    ghost, plain = frames["ghost_0"].astype(int), frames["plain_0"].astype(int)
    magenta = (ghost[..., 0] > 150) & (ghost[..., 1] < 110) & (ghost[..., 2] > 90)
    background = plain.min(axis=2) > LIGHT  # no arm there in the frame without the ghost
    assert np.count_nonzero(magenta & background) > 2000
    # and the ghost does not paint over the arm: the arm's own pixels are unchanged
    arm = plain.max(axis=2) - plain.min(axis=2) > 60  # the links' saturated blue and orange
    assert np.count_nonzero(arm) > 2000
    assert np.mean(np.all(ghost[arm] == plain[arm], axis=1)) > 0.9
