"""Faults of the command line, the library API, the loop, the video and the ISM checks
(issue 14, D12-D24): each is one line naming what is wrong (exit 2 from the CLI, a package
exception from the API), nothing written, no traceback, no stray output."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
import tomli_w

import mpcism_mj
from mpcism_mj.cli import command_line, main
from tests.conftest import CART

CONTROLLERS = Path(__file__).resolve().parent.parent / "controllers"
SHORT = ["--set", "sim.duration=0.1"]


def _one_line_exit_2(capsys, argv: list[str], message: str) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("mpcism-mj: error: ") and message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def _python(*args: str, env: dict | None = None, cwd: Path | None = None, **kw):
    return subprocess.run(
        [sys.executable, *args],
        capture_output=True,
        text=True,
        check=False,
        cwd=cwd,
        env={**os.environ, **(env or {})},
        timeout=300,
        **kw,
    )


# D12: a command written for a user to paste is quoted -----------------------------------------

HOSTILE = "$(touch PWNED)"


def _pasted(command: str, cwd: Path) -> list[str]:
    """What a shell passes to ``mpcism-mj`` when ``command`` is pasted (a function in its
    place prints the words it gets)."""
    shell = f'mpcism-mj() {{ printf "%s\\n" "$@"; }}\n{command}\n'
    proc = subprocess.run(
        ["bash", "-c", shell], cwd=cwd, capture_output=True, text=True, check=True
    )
    return proc.stdout.splitlines()


def test_the_compare_command_line_is_quoted_word_by_word(tmp_path):
    words = [
        "compare",
        f"a b;{HOSTILE}.toml",
        "--set",
        f"plant.model='{HOSTILE}'",
        "--set",
        "sim.x0=[1, 2]",
    ]
    command = command_line(*words[:2], overrides=[words[3], words[5]])
    assert _pasted(command, tmp_path) == words
    assert shlex.split(command) == ["mpcism-mj", *words]
    assert not (tmp_path / "PWNED").exists()
    # words with nothing to quote stay as they are (the README's commands read the same)
    assert command_line("compare", "cart_multirate", overrides=["sim.duration=1.0"]) == (
        "mpcism-mj compare cart_multirate --set sim.duration=1.0"
    )


@pytest.mark.slow  # five short runs and a figure: about 6 s
def test_comparison_md_runs_no_embedded_command_when_pasted(tmp_path, capsys):
    folder = tmp_path / "where $(touch PWNED) is"
    folder.mkdir()
    model = folder / f"{HOSTILE}.xml"
    shutil.copy(CART, model)
    config = folder / "a b.toml"
    shutil.copy(CONTROLLERS / "cart_multirate.toml", config)
    out = tmp_path / "cmp"
    overrides = [f"plant.model='{model}'", "sim.duration=0.1"]
    argv = ["compare", str(config), "--out", str(out)]
    assert main([*argv, *(w for o in overrides for w in ("--set", o))]) == 0
    capsys.readouterr()
    text = (out / "comparison.md").read_text()
    command = text.split("```\n")[1].strip()
    assert _pasted(command, tmp_path) == [
        "compare",
        str(config),
        "--set",
        overrides[0],
        "--set",
        overrides[1],
    ]
    assert not list(tmp_path.rglob("PWNED"))


def test_the_reproduce_title_quotes_its_overrides(monkeypatch, tmp_path):
    from mpcism_mj import reproduce

    titles = []
    monkeypatch.setattr(reproduce, "format_table", lambda rows, bounds, title: titles.append(title))
    monkeypatch.setattr(reproduce.results, "atomic_folder", _refuse)
    with pytest.raises(_Stop):
        reproduce.table1(tmp_path / "t1", ["sim.duration=0.2", "sim.x0=[-1.0, 0.5]"])
    flags = "--set sim.duration=0.2 --set 'sim.x0=[-1.0, 0.5]'"
    assert titles == [f"cart_event_triggered, 0.2 s, {flags}"]


class _Stop(Exception):
    pass


def _refuse(out):
    raise _Stop


# D13: an unusable MUJOCO_GL ----------------------------------------------------------------


def test_a_gl_backend_mujoco_refuses_at_import_leaves_mujoco_usable(tmp_path, monkeypatch):
    """mpcism_mj._mujoco against a stand-in ``mujoco`` that fails as MuJoCo 4 does when
    MUJOCO_GL names no backend it knows: the import succeeds with GL disabled, the variable
    is the user's again afterwards and GL_ERROR says why."""
    fake = tmp_path / "mujoco"
    fake.mkdir()
    (fake / "__init__.py").write_text(
        "import os\n"
        "seen = os.environ['MUJOCO_GL']\n"
        "if seen not in ('', 'disable', 'egl'):\n"
        "    raise RuntimeError(f'invalid value for environment variable MUJOCO_GL: {seen}')\n"
    )
    source = Path(__file__).resolve().parent.parent / "mpcism_mj" / "_mujoco.py"
    monkeypatch.syspath_prepend(str(tmp_path))
    for value, error in (
        ("foo", "invalid value for environment variable MUJOCO_GL: foo"),
        ("egl", None),
    ):
        monkeypatch.delitem(sys.modules, "mujoco")
        monkeypatch.setenv("MUJOCO_GL", value)
        import runpy

        guarded = runpy.run_path(str(source))
        assert guarded["mujoco"].__file__ == str(fake / "__init__.py")
        assert guarded["mujoco"].seen == ("disable" if error else value)
        assert guarded["GL_ERROR"] == error
        assert os.environ["MUJOCO_GL"] == value


@pytest.mark.slow
def test_every_module_takes_mujoco_from_the_guard():
    """A module that imports ``mujoco`` itself brings back D13 (an unusable MUJOCO_GL breaks
    ``--help``): the slow test below sees it in a fresh interpreter, this one in the default
    suite by reading the sources."""
    import ast

    package = Path(mpcism_mj.__file__).resolve().parent
    direct = []
    for path in sorted(package.rglob("*.py")):
        if path.name == "_mujoco.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            if any(name == "mujoco" or name.startswith("mujoco.") for name in names):
                direct.append(f"{path.relative_to(package)}:{node.lineno}")
    assert direct == [], direct


@pytest.mark.slow  # two fresh interpreters: about 10 s on a loaded 2-core machine
def test_an_invalid_mujoco_gl_breaks_neither_help_nor_run(tmp_path):
    env = {"MUJOCO_GL": "foo"}
    helped = _python("-m", "mpcism_mj", "--help", env=env)
    assert helped.returncode == 0 and helped.stdout.startswith("usage: mpcism-mj")
    assert helped.stderr == ""
    out = tmp_path / "r"
    ran = _python(
        "-m",
        "mpcism_mj",
        "run",
        "cart_ism_mpc",
        "--quiet",
        "--out",
        str(out),
        *SHORT,
        "--set",
        "video.kind='filmstrip'",
        env=env,
    )
    assert ran.returncode == 0, ran.stderr
    lines = [line for line in ran.stderr.splitlines() if not line.startswith("warning: ")]
    assert lines == [
        "video: MUJOCO_GL='foo' is unusable (invalid value for environment variable MUJOCO_GL: "
        "foo); no video written (MUJOCO_GL=egl or osmesa renders offscreen)"
    ]
    assert (out / "metrics.json").is_file() and not (out / "filmstrip.png").exists()


# D23: Ctrl-C while the numerical modules load ----------------------------------------------


class _InterruptImport:
    """A meta-path finder that raises KeyboardInterrupt on importing ``name``, as a Ctrl-C
    in the seconds SciPy, CasADi and MuJoCo take to load would."""

    def __init__(self, name: str) -> None:
        self.name = name

    def find_spec(self, fullname, path=None, target=None):
        if fullname == self.name:
            raise KeyboardInterrupt
        return None


def test_ctrl_c_while_main_imports_is_one_line_and_130(tmp_path, capsys, monkeypatch):
    monkeypatch.delitem(sys.modules, "mpcism_mj.running.build")
    monkeypatch.setattr(
        sys, "meta_path", [_InterruptImport("mpcism_mj.running.build"), *sys.meta_path]
    )
    out = tmp_path / "r"
    assert main(["run", "cart_ism_mpc", "--quiet", "--out", str(out), *SHORT]) == 130
    err = capsys.readouterr().err
    assert err == "mpcism-mj: interrupted; nothing was written for the unfinished run\n"
    assert list(tmp_path.iterdir()) == []


def test_importing_the_cli_loads_no_numerical_library():
    probe = "import sys, mpcism_mj.cli; print(sorted({m.split('.')[0] for m in sys.modules}))"
    loaded = _python("-c", probe).stdout
    for heavy in ("numpy", "scipy", "casadi", "mujoco", "pinocchio", "matplotlib"):
        assert f"'{heavy}'" not in loaded, loaded


def _console_script() -> str:
    script = Path(sys.executable).with_name("mpcism-mj")
    return str(script if script.is_file() else shutil.which("mpcism-mj"))


@pytest.mark.parametrize("entry", ["module", "console_script"])
@pytest.mark.slow
def test_ctrl_c_during_the_imports_of_a_real_process(tmp_path, entry):
    """SIGINT once NumPy has loaded (``-X importtime`` reports each import as it ends), while
    SciPy, CasADi, MuJoCo and Pinocchio are still loading."""
    head = ["-m", "mpcism_mj"] if entry == "module" else [_console_script()]
    out = tmp_path / "r"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-X",
            "importtime",
            *head,
            "run",
            "cart_ism_mpc",
            "--quiet",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    lines: list[str] = []
    sent = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line.rstrip("\n"))
            if not sent.is_set() and re.search(r"\|\s+numpy$", line.rstrip()):
                proc.send_signal(signal.SIGINT)
                sent.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    proc.wait(timeout=120)
    reader.join(timeout=10)
    said = [line for line in lines if not line.startswith("import time:")]
    assert sent.is_set()
    assert said == ["mpcism-mj: interrupted; nothing was written for the unfinished run"], said
    assert proc.returncode == 130
    assert not out.exists()


# D14: video.fps is bounded and the frames are streamed ---------------------------------------


@pytest.mark.parametrize("fps", ["0", "241", "1e9"])
def test_video_fps_out_of_range_is_one_line_exit_2(tmp_path, capsys, fps):
    out = tmp_path / "r"
    _one_line_exit_2(
        capsys,
        ["run", "arm_tracking", "--quiet", "--out", str(out), "--set", f"video.fps={fps}"],
        f"video.fps must be in (0, 240] frames per second, got {float(fps)}",
    )
    assert list(tmp_path.iterdir()) == []


def test_video_frames_go_to_the_encoder_one_by_one(tmp_path, monkeypatch):
    """Each frame is appended to imageio-ffmpeg's writer before the next is rendered, so
    the frames of a run are never all in memory at once."""
    from types import SimpleNamespace

    import imageio.v2

    from mpcism_mj.config import VideoConfig
    from mpcism_mj.running import video

    events: list[str] = []

    class Renderer:
        def __init__(self, stack, width, height):
            pass

        def frame(self, result, t):
            events.append("render")
            return np.zeros((4, 4, 3), dtype=np.uint8)

        def close(self):
            events.append("close")

    class Writer:
        def __init__(self, path, **kwargs):
            self.path = path

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            Path(self.path).write_bytes(b"mp4")

        def append_data(self, frame):
            events.append("append")

    monkeypatch.setattr(video, "FrameRenderer", Renderer)
    monkeypatch.setattr(imageio.v2, "get_writer", Writer)
    stack = SimpleNamespace(config=SimpleNamespace(video=VideoConfig(fps=240.0), name="arm"))
    path = video.render(tmp_path, stack, SimpleNamespace(sim_s=0.5), "mp4")
    assert path == tmp_path / "video.mp4" and path.read_bytes() == b"mp4"
    assert events == ["render", "append"] * 121 + ["close"]  # t = 0, 1/240, ..., 0.5 s


# D15: G B invertible by its condition, not by a determinant that scales with m -------------


def _chain(m: int, gain: float):
    """m decoupled double integrators, x = [q, v] (2m,), B = [0; gain I] (2m, m)."""

    A = np.block([[np.zeros((m, m)), np.eye(m)], [np.zeros((m, 2 * m))]])
    return A, np.vstack([np.zeros((m, m)), gain * np.eye(m)])


def test_a_well_conditioned_g_b_of_seven_inputs_is_accepted_however_small():

    from mpcism_mj.control.ism import ContinuousISM, sliding_rows

    A, B = _chain(7, 1e-3)
    rotation = np.linalg.qr(np.random.default_rng(0).normal(size=(7, 7)))[0]
    for G in ((), np.hstack([np.zeros((7, 7)), np.eye(7)]), rotation @ B.T):
        rows = sliding_rows(G, B)  # G B = 1e-6 I, 1e-3 I, 1e-6 x a rotation: cond 1
        assert np.linalg.cond(rows @ B) == pytest.approx(1.0)
    ism = ContinuousISM(A, B, rotation @ B.T, np.full(7, 0.5), 1e-3)
    x = np.random.default_rng(1).normal(size=14)
    ism.reset(np.zeros(14))
    ism.update(x, np.zeros(7))
    # u_ISM = -U_max sgn((G B)^-1 Sigma), Sigma = G x - phi(0) = G x (13)
    expected = -0.5 * np.sign(np.linalg.solve(rotation @ B.T @ B, rotation @ B.T @ x))
    np.testing.assert_array_equal(ism.u_ism, expected)


def test_a_singular_g_b_message_never_suggests_the_g_that_failed():

    from mpcism_mj.control.ism import sliding_rows
    from mpcism_mj.errors import ConfigError

    # B of full rank whose columns differ by 1e7 in scale: B'B has cond 1e14, so the
    # default G = B' is singular; the pseudo-inverse (G B = I) is suggested, and works.
    B = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1e-7]])
    with pytest.raises(ConfigError) as refused:
        sliding_rows((), B)
    message = str(refused.value)
    assert message.startswith("ism.G: G B = [[1, 0], [0, 1e-14]] is not invertible; choose G")
    assert "G = (B'B)^-1 B', the pseudo-inverse of B (G B = I" in message
    assert "leave ism.G empty" not in message and "\n" not in message
    sliding_rows(np.linalg.pinv(B), B)
    # A G of its own that fails gets the default, which works here.
    _, B = _chain(7, 1e-3)
    G = np.hstack([np.zeros((7, 7)), np.eye(7)])
    G[6] = G[5]
    with pytest.raises(ConfigError, match=r"e\.g\. G = B' \(leave ism\.G empty\)$"):
        sliding_rows(G, B)
    # Inputs along the same direction: no G can help, and the message says so.
    B = np.array([[0.0, 0.0], [1.0, 2.0]])
    with pytest.raises(ConfigError, match=r"and no G makes it so: B has rank 1 for 2 inputs"):
        sliding_rows((), B)


@pytest.mark.slow
def test_a_g_scaled_by_a_power_of_two_runs_the_same_trajectory():
    """G = 2^-20 B' on the two carts (det G B = 2^-40 m1^-2 m2^-2: the determinant test
    refused it) is the same sliding surface: bit for bit the same run, Sigma scaled."""

    base = mpcism_mj.load_config("two_carts_ism_mpc", ["sim.duration=0.1"])
    _, default, _ = mpcism_mj.run(base)
    B = mpcism_mj.build(base).nominal.B0
    G = (2.0**-20 * B.T).tolist()
    _, scaled, _ = mpcism_mj.run(base, [f"ism.G={G}"])
    for key in ("x", "u", "u_ism", "u_mpc"):
        np.testing.assert_array_equal(scaled.trace[key], default.trace[key], err_msg=key)
    np.testing.assert_array_equal(scaled.trace["sigma"], 2.0**-20 * default.trace["sigma"])


# D21: the API's errors are the package's, one line, naming what is wrong -------------------


def _refused(call, error, message: str) -> None:
    with pytest.raises(error) as caught:
        call()
    assert type(caught.value) is error
    assert str(caught.value) == message


def _returns(value, m: int = 1):
    """A Controller whose step returns ``value``."""

    class Returns(mpcism_mj.Controller):
        def __init__(self):
            self.m = m

        def step(self, i, x):
            return value

    return Returns()


@pytest.mark.parametrize(
    ("value", "got"),
    [
        (None, "None"),
        ("1.0", "'1.0'"),
        (1.0, "a scalar (float)"),
        ([[0.5]], "shape (1, 1) (list)"),
        ((0.1, 0.2, 0.3), "shape (3,) (tuple)"),
        ([None], "an array of object (list)"),
        ([0.1, [0.2]], "a list that is not an array"),
    ],
)
def test_a_controller_returning_a_wrong_command_is_one_line(value, got):

    _refused(
        lambda: mpcism_mj.run("cart_ism_mpc", ["sim.duration=0.01"], controller=_returns(value)),
        mpcism_mj.ControllerError,
        f"controller: Returns.step(i, x) returned {got}; it must return u of shape (1,), one "
        f"number per input [N, N m]",
    )


def test_a_wrong_command_behind_the_arms_inner_loop_is_one_line():
    _refused(
        lambda: mpcism_mj.run("arm_tracking", ["sim.duration=0.01"], controller=_returns(None, 2)),
        mpcism_mj.ControllerError,
        "controller: Returns.step(i, x) returned None; it must return v of shape (2,), one "
        "number per input [rad/s^2]",
    )


def test_a_simple_controller_law_returning_none_is_one_line():

    class Forgets(mpcism_mj.SimpleController):
        def law(self, t, x):
            pass  # forgot the return

    _refused(
        lambda: mpcism_mj.run("cart_ism_mpc", ["sim.duration=0.01"], controller=Forgets(1)),
        mpcism_mj.ControllerError,
        "controller: Forgets.law(t, x) returned None; it must return u of shape (1,), one "
        "number per input [N, N m]",
    )


def test_controller_objects_that_are_not_controllers_are_one_line():

    class NoSuper(mpcism_mj.SimpleController):
        def __init__(self, gain):
            self.gain = gain  # no super().__init__(m)

        def law(self, t, x):
            return np.array([-self.gain * x[0]])

    class NoM(mpcism_mj.Controller):
        def step(self, i, x):
            return np.zeros(1)

    def law(t, x):
        return np.zeros(1)

    bad_m = NoM()
    bad_m.m = "1"
    cases = [
        (
            NoSuper(1.0),
            "controller: NoSuper.__init__ must call super().__init__(m) (SimpleController sets "
            "its number of inputs m there)",
        ),
        (NoM(), "controller: NoM has no m (its number of inputs); set self.m in its __init__"),
        (
            law,
            "controller: got the function law; a controller is a mpcism_mj.Controller (for a "
            "law u = f(t, x), subclass mpcism_mj.SimpleController and return it from law)",
        ),
        (NoM, "controller: got the class NoM; pass an instance, NoM(...)"),
        ("pd", "controller: got a str; expected a mpcism_mj.Controller"),
        (bad_m, "controller: NoM.m must be a whole number >= 1, got '1'"),
    ]
    config = mpcism_mj.load_config("cart_ism_mpc", ["sim.duration=0.01"])
    for controller, message in cases:
        _refused(
            lambda c=controller: mpcism_mj.build(config, controller=c),
            mpcism_mj.ControllerError,
            message,
        )


@pytest.mark.slow
def test_build_takes_what_run_takes(tmp_path):

    table = {"plant": {"model": "cart_spring_damper"}, "sim": {"duration": 0.05}}
    path = tmp_path / "short.toml"
    path.write_text(tomli_w.dumps(table))
    traces = [mpcism_mj.simulate(mpcism_mj.build(source)).trace["x"] for source in (table, path)]
    _, result, _ = mpcism_mj.run(table)
    for trace in traces:
        np.testing.assert_array_equal(trace, result.trace["x"])
    _refused(
        lambda: mpcism_mj.build(3),
        mpcism_mj.ConfigError,
        "config must be a controller name, a path, a dict of tables or a mpcism_mj.Config "
        "(mpcism_mj.load_config), got a int",
    )


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ([1], "overrides[0] must be a 'KEY=VALUE' string, got 1 (int)"),
        (["sim.seed=1", None], "overrides[1] must be a 'KEY=VALUE' string, got None (NoneType)"),
        (
            "sim.seed=1",
            "overrides must be a list of 'KEY=VALUE' strings, got the str 'sim.seed=1'; put it "
            "in a list",
        ),
        ({"sim.seed": 1}, "overrides must be a list of 'KEY=VALUE' strings, got a dict"),
    ],
)
def test_overrides_that_are_not_strings_are_one_line(overrides, message):

    for config in ("cart_ism_mpc", {"sim": {"duration": 0.1}}):
        _refused(lambda c=config: mpcism_mj.run(c, overrides), mpcism_mj.ConfigError, message)


def test_an_integer_too_large_for_a_float_is_one_line(tmp_path, capsys):

    message = "sim.duration must be a finite number, got an integer too large for a float"
    _refused(
        lambda: mpcism_mj.run({"sim": {"duration": 10**400}}),
        mpcism_mj.ConfigError,
        f"{message} (about 10^400)",
    )
    _refused(
        lambda: mpcism_mj.load_config("cart_ism_mpc", [f"sim.x0=[{10**309}, 0.0]"]),
        mpcism_mj.ConfigError,
        "sim.x0[0] must be a finite number, got an integer too large for a float (about 10^309)",
    )
    out = tmp_path / "r"
    argv = ["run", "cart_ism_mpc", "--quiet", "--out", str(out)]
    _one_line_exit_2(capsys, [*argv, "--set", f"sim.duration={10**400}"], message)
    assert list(tmp_path.iterdir()) == []


# D22: the controller cannot rewrite the trace it is given ----------------------------------


def test_a_controller_writing_into_x_leaves_the_trace_as_measured():

    class PD(mpcism_mj.SimpleController):
        def law(self, t, x):
            return np.array([-3.0 * x[0] - 2.0 * x[1]])

    class Vandal(PD):
        """The same PD, trying to overwrite the x0 and the states it is given."""

        refused = 0

        def reset(self, x0, trace):
            super().reset(x0, trace)
            try:
                x0[0] = 99.0
            except ValueError:
                self.refused += 1

        def law(self, t, x):
            u = super().law(t, x)
            try:
                x[:] = 0.0
            except ValueError:
                self.refused += 1
            return u

    overrides = ["sim.duration=0.05"]
    stack, result, _ = mpcism_mj.run("cart_ism_mpc", overrides, controller=Vandal(1))
    assert stack.controller.refused == len(result.trace["t"]) + 1 == 102
    assert result.trace["x"][0].tolist() == [-2.2, 1.7] and stack.x0.tolist() == [-2.2, 1.7]
    _, clean, _ = mpcism_mj.run("cart_ism_mpc", overrides, controller=PD(1))
    for key in ("x", "u", "u_cmd"):
        np.testing.assert_array_equal(result.trace[key], clean.trace[key], err_msg=key)


@pytest.mark.parametrize("name", ["cart_ism_mpc", "two_carts_ism_mpc"])
@pytest.mark.slow
def test_the_plants_recorder_writes_what_read_writes(name):

    plant = mpcism_mj.build(mpcism_mj.load_config(name, ["sim.duration=0.01"])).plant
    plant.reset(np.arange(plant.n, dtype=float) + 0.5)
    rows = np.zeros((3, plant.n))
    plant.recorder(rows)(2)
    expected = np.zeros(plant.n)
    plant.read(expected)
    np.testing.assert_array_equal(rows[2], expected)
    assert expected.any() and not rows[:2].any()


# D24: a run whose trace cannot fit in memory is refused at build ---------------------------


def test_a_trace_larger_than_the_memory_is_refused_naming_sim_duration(
    tmp_path, capsys, monkeypatch
):
    from mpcism_mj.running import build, loop

    monkeypatch.setattr(build, "memory_bytes", lambda: 200_000_000)  # a machine of 0.2 GB
    monkeypatch.setattr(loop, "simulate", _never)  # refused at build: nothing is simulated
    out = tmp_path / "r"
    # 2000 s at 0.5 ms: 4000001 samples x (1 + 4 n + 8 m = 17 columns) x 8 bytes = 0.544 GB,
    # under MAX_SAMPLES (2e7), over half of the memory
    argv = ["run", "cart_ism_mpc", "--quiet", "--out", str(out), "--set", "sim.duration=2000"]
    _one_line_exit_2(
        capsys,
        argv,
        "sim.duration = 2000 s is 4e+06 physics samples, a trace of about 0.544 GB, more than "
        "the 0.1 GB a run may take here (50% of 0.2 GB of memory); shorten the run",
    )
    assert list(tmp_path.iterdir()) == []
    # every state and input counts: two carts (n 4, m 2) take more per sample than one
    assert build.trace_bytes(10, 4, 2) == 10 * 33 * 8 > build.trace_bytes(10, 2, 1)


def _never(*args, **kwargs):
    raise AssertionError("simulated a run that should have been refused")


def test_the_machines_memory_is_read():
    from mpcism_mj.running.build import memory_bytes

    memory = memory_bytes()
    assert memory is None or memory > 100_000_000


# D23: messages that say the right thing ----------------------------------------------------


@pytest.mark.parametrize(
    ("name", "override", "message"),
    [
        ("cart_ism_mpc", "ism.Umax=[0.5, 0.5]", "ism.Umax must have 1 entry, got 2"),
        (
            "cart_ism_mpc",
            "disturbance.damping=[0.1, 0.2]",
            "disturbance.damping must have 1 entry, got 2",
        ),
        (
            "two_carts_ism_mpc",
            "ism.Umax=[0.5, 0.5, 0.5]",
            "ism.Umax must have 1 or 2 entries (one per input), got 3",
        ),
        (
            "cart_multirate",
            "allocation.table=[[0.0, 1.0, 2.0]]",
            "allocation.table[0] must give 1 U_ism value, got 2",
        ),
    ],
)
def test_a_per_channel_message_for_one_channel_says_1_entry(
    tmp_path, capsys, name, override, message
):
    argv = ["run", name, "--quiet", "--out", str(tmp_path / "r"), "--set", override]
    err = _one_line_exit_2(capsys, argv, message)
    assert "1 or 1" not in err


def test_a_campaign_run_that_varies_nothing_is_named_without_empty_brackets(tmp_path, capsys):
    argv = ["campaign", "cart_ism_mpc", "--runs", "2", "--quiet", "--out", str(tmp_path / "c")]
    outside = "sim.x0[0] = 9 is outside the state bounds"
    err = _one_line_exit_2(capsys, [*argv, "--set", "sim.x0=[9.0, 0.0]"], outside)
    assert err.startswith("mpcism-mj: error: run 0: sim.x0[0]"), err
    varied = [*argv, "--vary", "sim.x0[0]=uniform(8.5, 9.5)"]
    err = _one_line_exit_2(capsys, varied, "is outside the state bounds")
    assert re.match(r"mpcism-mj: error: run 0 \(sim\.x0\[0\]=[0-9.]+\): ", err), err


@pytest.fixture(scope="module")
def lopsided(tmp_path_factory) -> Path:
    """The cart with the asymmetric actuator range [-1, 3] N."""
    path = tmp_path_factory.mktemp("model") / "lopsided.xml"
    path.write_text(CART.read_text().replace('ctrlrange="-2 2"', 'ctrlrange="-1 3"'))
    return path


@pytest.mark.parametrize(
    ("name", "overrides", "message"),
    [
        # u_min = -u_max = -2 is the side beyond the range's -1
        (
            "cart_ism_mpc",
            ["constraints.u_max=2.0"],
            "constraints.u_min (not given: -constraints.u_max): [-2, 2] is looser than the MJCF's "
            "actuator_ctrlrange [-1, 3] of 'force'; the file may tighten the model's limits, never "
            "loosen them; give constraints.u_min for it",
        ),
        (
            "cart_ism_mpc",
            ["constraints.u_max=4.0", "constraints.u_min=-1.0"],
            "constraints.u_max: [-1, 4] is looser than the MJCF's actuator_ctrlrange [-1, 3]",
        ),
        (
            "cart_ism_mpc",
            ["constraints.u_max=3.0", "constraints.u_min=0.5"],
            "constraints.u_min must be < 0, got 0.5",
        ),
        # U_max = 1 takes all of the lower side's 1 N, not of u_max's 3 N
        (
            "cart_ism_mpc",
            ["constraints.u_max=3.0", "constraints.u_min=-1.0", "ism.Umax=1.0"],
            "ism.Umax must be < -constraints.u_min (1), got 1: the MPC would have no input left",
        ),
        (
            "cart_multirate",
            ["constraints.u_max=3.0", "constraints.u_min=-1.0", "allocation.table=[[0.0, 1.5]]"],
            "allocation.table[0]: U_ism must be in [0, -constraints.u_min) = [0, 1.0), got 1.5",
        ),
    ],
)
def test_an_asymmetric_ctrlrange_names_the_side_at_fault(
    tmp_path, capsys, lopsided, name, overrides, message
):
    argv = [
        "run",
        name,
        "--quiet",
        "--out",
        str(tmp_path / "r"),
        "--set",
        f"plant.model='{lopsided}'",
    ]
    _one_line_exit_2(capsys, [*argv, *(w for o in overrides for w in ("--set", o))], message)
    assert list(tmp_path.iterdir()) == []


NUMPY_WARNING = r"(overflow|invalid value|divide by zero) encountered"


@pytest.mark.parametrize(
    ("name", "override", "message"),
    [
        (
            "cart_ism_mpc",
            "assume.matched_amplitude=1e308",
            "scheme 'ism_mpc': the design's arithmetic failed (overflow encountered in dot); the "
            "largest value given is assume.matched_amplitude = 1e+308, too large for a float",
        ),
        (
            "cart_multirate",
            "assume.matched_amplitude=1e308",
            "scheme 'multirate': the design's arithmetic failed (overflow encountered in "
            "multiply); the largest value given is assume.matched_amplitude = 1e+308, too large "
            "for a float",
        ),
        (
            "cart_ism_mpc",
            "disturbance.unmatched_bound=1e308",
            "disturbance.unmatched_bound = 1e+308 is too large: the range of its uniform draw "
            "(twice the bound) overflows a float",
        ),
    ],
)
def test_a_bound_beyond_a_float_is_one_line_without_numpy_warnings(
    tmp_path, capsys, name, override, message
):
    argv = ["run", name, "--quiet", "--out", str(tmp_path / "r"), "--set", override]
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=NUMPY_WARNING)  # would print before the line
        _one_line_exit_2(capsys, argv, message)


def test_a_zero_row_of_the_terminal_constraints_is_skipped_not_divided_by():
    from mpcism_mj.control.mpc import ellipsoid_level

    P = np.diag([2.0, 8.0])
    H = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])  # a K row of zeros, then the box
    h = np.array([1.0, 3.0, 2.0])
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=NUMPY_WARNING)
        level = ellipsoid_level(P, H, h)
    assert level == min(3.0**2 * 2.0, 2.0**2 * 8.0)  # h_i^2 / (a_i' P^-1 a_i)


def test_a_near_zero_gain_actuator_and_a_diverging_run_raise_no_numpy_warning(tmp_path):
    """A gear of 1e-300 makes the LQR gain exactly 0 (the ellipsoid level divided by it); a
    start at 1e300 diverges at once (its metrics' squares overflow): neither warns."""
    model = tmp_path / "weak.xml"
    model.write_text(CART.read_text().replace('gear="1"', 'gear="1e-300"'))
    runs = [
        ([f"plant.model='{model}'"], "ok"),
        (["sim.x0=[1e300, 0.0]", "sim.allow_infeasible_x0=true"], "diverged before t = 0.0005 s"),
    ]
    for overrides, status in runs:
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message=NUMPY_WARNING)
            _, _, metrics = mpcism_mj.run("cart_ism_mpc", ["sim.duration=0.1", *overrides])
        assert metrics["status"].startswith(status)


# OSQP prints nothing at a solve ------------------------------------------------------------


def test_osqp_solves_print_nothing_from_c(capfd, design):
    """OSQP's polish step writes "Polishing not needed ..." to C's stdout at every solve
    whatever its verbose option says; the solve holds file descriptor 1 back meanwhile
    (capfd sees that descriptor, as a terminal would)."""
    from mpcism_mj.control.mpc import LinearMPC

    mpc = LinearMPC(design, "osqp")
    capfd.readouterr()
    for x in ([-2.2, 1.7], [0.3, -0.2], [-2.8, 0.5], [0.0, 0.0]):
        mpc.solve(np.array(x))
    print("after the solves")
    out = capfd.readouterr().out
    assert out == "after the solves\n", out


@pytest.mark.slow  # a fresh interpreter: about 6 s on a loaded 2-core machine
def test_a_run_with_osqp_prints_only_its_table(tmp_path):
    out = tmp_path / "r"
    proc = _python(
        "-m",
        "mpcism_mj",
        "run",
        "cart_ism_mpc",
        "--out",
        str(out),
        "--set",
        "sim.duration=0.6",
        "--set",
        "mpc.solver='osqp'",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Polishing" not in proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "cart_ism_mpc: 0.6 s simulated, scheme ism_mpc"
    assert lines[-1] == f"run folder: {out}"
    assert json.loads((out / "metrics.json").read_text())["n_mpc_solves"] == 4


def test_a_huge_truth_is_the_plants_problem_a_diverged_run_in_one_line(tmp_path, capsys):
    # The design reads [assume] only: 1e308 N on the plant side is no design error; the plant
    # blows up at its first step, and the run says so in one line (status 1, folder written).
    argv = [
        "run",
        "cart_ism_mpc",
        "--quiet",
        "--out",
        str(tmp_path / "r"),
        "--set",
        "disturbance.matched_amplitude=1e308",
        "--set",
        "sim.duration=0.01",
    ]
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=NUMPY_WARNING)
        assert main(argv) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("mpcism-mj")]
    assert len(err) == 1 and err[0].startswith("mpcism-mj: run diverged before t = 0.0005 s")
    assert (tmp_path / "r" / "metrics.json").is_file()
