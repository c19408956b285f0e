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


# ---------------------------------------------------------------------------------------------
# comparison figures, from fake rows (no simulation)

ARM_INFO = SimpleNamespace(
    nq=2,
    state_names=("shoulder position", "elbow position", "shoulder velocity", "elbow velocity"),
    state_units=("rad", "rad", "rad/s", "rad/s"),
    input_names=("shoulder", "elbow"),
    input_units=("N m", "N m"),
)
CART_INFO = SimpleNamespace(
    state_names=("slide position", "slide velocity"),
    state_units=("m", "m/s"),
    input_names=("force",),
    input_units=("N",),
)
ARM_LIMITS = np.array([[-80.0, 80.0], [-40.0, 40.0]])  # [N m] planar_arm.xml's ctrlrange
VARIANTS = ("computed-torque PD", "ID + MPC/ISM", "ID + multirate MPC/ISM")


def _rows(info, u_bounds, x_bounds, amplitude, samples=401):
    """Fake compare rows: sine states and inputs of ``amplitude`` [input units]."""
    t = np.arange(samples) * 1e-3
    n, m = len(info.state_names), len(info.input_names)
    rows = []
    for k, label in enumerate(VARIANTS):
        stack = SimpleNamespace(
            info=info,
            controller=None,
            u_bounds=u_bounds,
            x_bounds=x_bounds,
            schedule=SimpleNamespace(dt=1e-3),
            config=SimpleNamespace(name="arm_tracking", sim=SimpleNamespace(seed=0)),
        )
        wave = np.sin(2 * np.pi * t + k)[:, None]
        trace = {
            "t": t,
            "x": wave * np.ones(n),
            "x_ref": (1.0 + 1e-3 * (k + 1)) * wave * np.ones(n),
            "u": amplitude * wave * np.ones(m),
            "u_mpc": 0.9 * amplitude * wave * np.ones(m),
        }
        rows.append(SimpleNamespace(label=label, stack=stack, result=SimpleNamespace(trace=trace)))
    return rows


def _legend(fig):
    return [text.get_text() for text in fig.legends[0].get_texts()]


def _close(fig):
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_arm_comparison_is_a_panel_per_variant_and_joint_with_units():
    from mpcism_mj.running.compare_plots import arm_comparison

    rows = _rows(ARM_INFO, ARM_LIMITS, np.full((4, 2), [-3.0, 3.0]), amplitude=10.0)
    fig = arm_comparison(rows, 0.02)
    try:
        upper, lower = fig.subfigs
        nq = ARM_INFO.nq
        assert len(upper.axes) == nq and len(lower.axes) == len(VARIANTS) * nq
        grid = np.array(lower.axes).reshape(len(VARIANTS), nq)
        for j in range(nq):
            unit = ARM_INFO.input_units[j]
            assert all(ax.get_ylabel() == f"torque [{unit}]" for ax in grid[:, j])
            assert upper.axes[j].get_ylabel().endswith("error| [mrad]")
            assert upper.axes[j].get_yscale() == "log"
            # y fitted to the data (|u| <= 10 N m), shared down the column, not +-80
            lo, hi = grid[0, j].get_ylim()
            assert -12.0 < lo < -9.0 and 9.0 < hi < 12.0
            assert all(ax.get_ylim() == (lo, hi) for ax in grid[:, j])
        assert [ax.get_xlabel() for ax in grid[-1]] == ["t [s]"] * nq
        assert all(ax.get_xlabel() == "t [s]" for ax in upper.axes)
        # the limits are far off the fitted axis: named in the column titles, not drawn
        assert "shoulder torque limit ±80 N m: off the axis" in grid[0, 0].get_title()
        assert "elbow torque limit ±40 N m: off the axis" in grid[0, 1].get_title()
        assert _legend(fig) == list(VARIANTS)
        # each row names its variant
        assert [ax.texts[0].get_text() for ax in grid[:, 0]] == list(VARIANTS)
    finally:
        _close(fig)


def test_arm_comparison_draws_the_limits_in_range_and_names_them():
    from mpcism_mj.running.compare_plots import arm_comparison

    rows = _rows(ARM_INFO, ARM_LIMITS, np.full((4, 2), [-3.0, 3.0]), amplitude=70.0)
    fig = arm_comparison(rows, 0.02)
    try:
        legend = _legend(fig)
        assert "shoulder torque limit ±80 N m" in legend  # 70 N m: +-80 within reach
        assert "elbow torque limit ±40 N m" in legend  # 70 N m beyond +-40
        grid = np.array(fig.subfigs[1].axes).reshape(len(VARIANTS), 2)
        for ax, limit in ((grid[1, 0], 80.0), (grid[1, 1], 40.0)):
            levels = sorted({line.get_ydata()[0] for line in ax.get_lines()[1:]})
            assert levels == [-limit, limit]
            lo, hi = ax.get_ylim()
            assert lo < -limit and hi > limit
        assert "off the axis" not in grid[0, 0].get_title()
    finally:
        _close(fig)


def test_cart_comparison_is_a_panel_per_variant_and_input(tmp_path):
    from PIL import Image

    from mpcism_mj import compare
    from mpcism_mj.running.compare_plots import cart_comparison

    rows = _rows(CART_INFO, np.array([[-2.0, 2.0]]), np.full((2, 2), [-1.2, 1.2]), 1.5)
    fig = cart_comparison(rows)
    try:
        upper, lower = fig.subfigs
        assert len(upper.axes) == 2 and len(lower.axes) == len(VARIANTS) * 1
        assert [ax.get_ylabel() for ax in upper.axes] == [
            "slide position [m]",
            "slide velocity [m/s]",
        ]
        assert all(ax.get_ylabel() == "force [N]" for ax in lower.axes)
        legend = _legend(fig)
        assert "force limit ±2 N" in legend
        assert "slide position limit ±1.2 m" in legend
        assert "applied $u$ (grey)" in legend and set(VARIANTS) <= set(legend)
    finally:
        _close(fig)
    path = compare.figure(rows, tmp_path / "comparison.png")
    assert path.name == "comparison.png"
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert np.allclose(image.info["dpi"], 110, atol=0.5)
