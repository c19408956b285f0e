"""Sensing and actuation as on hardware (issue 15, docs/realism.md).

Each non-ideality changes the trace the way it should (noise, quantization, the estimated
velocity, delays, the actuator's first-order lag, each against an independent computation);
the controller sees the measured state while the metrics stay on the true one; with every
non-ideality off the loop has no stage at all (the shipped traces are held bit for bit by
``tests/test_reference_traces.py``) and a stage that changes nothing gives the ideal trace;
the assumption report says when the truth's noise or delay exceeds ``assume.noise`` /
``assume.delay``; the realism command makes its tables.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from mpcism_mj import (
    ConfigError,
    DesignWarning,
    SimpleController,
    build,
    load_config,
    run,
    simulate,
)
from mpcism_mj.config import SensingConfig
from mpcism_mj.plant.actuation import Actuator
from mpcism_mj.plant.sensing import SEED_STREAM, Sensor
from mpcism_mj.resources import model_path
from tests.test_belief import design_of

SHORT = "sim.duration=0.3"
DT = 0.0005  # the cart's physics step [s]
# The cart at rest at its equilibrium, nothing unknown: a clean open-loop step response.
AT_REST = ["sim.x0=[0.0, 0.0]", "disturbance.kind='none'", "sim.duration=0.05"]


def quiet(name, overrides, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run(name, overrides, **kwargs)


class Step(SimpleController):
    """u = ``value`` from t = 0 (an open-loop step); records the states it was given."""

    def __init__(self, value: float = 1.0) -> None:
        super().__init__(m=1)
        self.value = value
        self.seen: list[np.ndarray] = []

    def law(self, t: float, x: np.ndarray) -> np.ndarray:
        self.seen.append(x.copy())
        return np.array([self.value])


class Replay(SimpleController):
    """u = the given sequence (rows, 1), one row per physics step."""

    def __init__(self, u: np.ndarray) -> None:
        super().__init__(m=1)
        self.u = u

    def law(self, t: float, x: np.ndarray) -> np.ndarray:
        return self.u[round(t / self.dt)]


# --- the ideal loop is the one without stages ------------------------------------------------


def test_with_everything_off_the_stack_has_no_stage_and_the_trace_no_x_meas():
    stack = build(load_config("cart_ism_mpc", [SHORT]))
    assert stack.sensing is None and stack.actuation is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = simulate(stack)
    assert "x_meas" not in result.trace


def test_a_stage_that_changes_nothing_gives_the_ideal_trace_bit_for_bit():
    # the general path (a sensing and an actuation stage) against the ideal loop, live
    _, ideal, _ = quiet("cart_ism_mpc", [SHORT])
    stack = build(load_config("cart_ism_mpc", [SHORT]))
    rows = stack.schedule.n_steps + 1
    stack.sensing = Sensor(SensingConfig(), 1, 1, DT, rows, 0)
    plant = stack.plant
    stack.actuation = Actuator(0, np.zeros(1), plant.model, plant.data, rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        staged = simulate(stack)
    for key in ("x", "u", "u_cmd", "u_ism", "sigma", "x_nom"):
        np.testing.assert_array_equal(staged.trace[key], ideal.trace[key], err_msg=key)
    np.testing.assert_array_equal(staged.trace["x_meas"], ideal.trace["x"])


# --- noise -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "overrides"), [("cart_ism_mpc", ["ism.variant='boundary'"]), ("cart_multirate", [])]
)
@pytest.mark.slow
def test_noise_raises_the_chattering_of_the_isms_that_are_continuous_in_sigma(name, overrides):
    # the boundary layer's linear part and the discrete ISM's d_hat pass the noise on
    ov = [SHORT, *overrides]
    clean = quiet(name, ov)[2]["u_tv_per_s"]
    assert quiet(name, [*ov, "sensing.noise=0.001"])[2]["u_tv_per_s"] > 5 * clean


@pytest.mark.parametrize(
    ("variant", "low", "high"),
    [("boundary", 50.0, np.inf), ("filtered", 0.8, 1.2), ("sign", 0.0, 1.0)],
)
@pytest.mark.slow
def test_in_sliding_mode_noise_raises_the_chattering_of_the_boundary_layer_only(variant, low, high):
    # near the origin, in sliding mode: the sampled sign law already alternates nearly every
    # step (noise makes its sign random: fewer switches), the filtered one is set by its filter
    ov = [SHORT, "sim.x0=[0.1, 0.0]", f"ism.variant='{variant}'"]
    clean = quiet("cart_ism_mpc", ov)[2]["u_tv_per_s"]
    noisy = quiet("cart_ism_mpc", [*ov, "sensing.noise=0.001"])[2]["u_tv_per_s"]
    assert low * clean < noisy < high * clean


def test_gaussian_noise_is_white_with_its_sigma_from_its_own_stream():
    sigma = 0.01
    stack, result, m = quiet("cart_ism_mpc", [SHORT, f"sensing.noise={sigma}"])
    tr = result.trace
    error = tr["x_meas"] - tr["x"]
    expected = np.random.default_rng([0, SEED_STREAM]).standard_normal(error.shape) * sigma
    np.testing.assert_allclose(error, expected, atol=1e-14)
    assert abs(error.std() / sigma - 1) < 0.1
    lag1 = np.corrcoef(error[1:, 0], error[:-1, 0])[0, 1]
    assert abs(lag1) < 0.1  # white
    # the disturbances drew exactly as without the sensor's noise
    ideal_stack = build(load_config("cart_ism_mpc", [SHORT]))
    np.testing.assert_array_equal(
        stack.plant.disturbances.items[1].steps, ideal_stack.plant.disturbances.items[1].steps
    )
    # the metrics are on the true state: x_RMS is the true trace's
    x = tr["x"][1:]
    assert m["x_rms"] == pytest.approx(math.sqrt(np.mean(np.sum(x**2, axis=1))), rel=1e-12)
    assert m["measurement_error_max"] == pytest.approx(np.abs(error).max(axis=0).tolist())


def test_uniform_noise_stays_inside_its_half_width():
    h = 0.004
    _, result, _ = quiet("cart_ism_mpc", [SHORT, f"sensing.noise=[{h}, 0.0]",
                                          "sensing.noise_kind='uniform'"])  # fmt: skip
    error = result.trace["x_meas"] - result.trace["x"]
    assert np.abs(error[:, 0]).max() <= h and np.abs(error[:, 0]).max() > 0.95 * h
    assert np.all(error[:, 1] == 0.0)  # per state: none on the velocity


def test_the_controller_is_given_the_measured_state():
    step = Step(0.0)
    _, result, _ = quiet("cart_ism_mpc", [SHORT, "sensing.noise=0.01"], controller=step)
    seen = np.array(step.seen)
    np.testing.assert_array_equal(seen, result.trace["x_meas"])
    assert not np.array_equal(seen, result.trace["x"])


@pytest.mark.slow
def test_on_the_arm_the_inverse_dynamics_of_the_trace_are_at_the_measured_state():
    _, result, _ = quiet("arm_tracking", ["sim.duration=0.1", "sensing.noise=0.001"])
    tr = result.trace
    np.testing.assert_allclose(tr["u_mpc"] + tr["u_ism"], tr["u_cmd"], atol=1e-9)


def test_the_event_triggered_sensor_works_on_the_measured_state():
    _, result, m = quiet("cart_event_triggered", [SHORT, "sensing.noise=0.001"])
    tr = result.trace
    assert "x_meas" in tr and m["n_up"] >= 1
    # the trigger error at t = 0 is the copy (x_hat(0) = the first measurement) minus it
    assert tr["trigger_error"][0] == 0.0


# --- quantization and the estimated velocity -------------------------------------------------


def test_quantized_positions_are_whole_multiples_of_the_resolution():
    res = 0.01
    _, result, _ = quiet("cart_ism_mpc", [SHORT, f"sensing.quantization={res}"])
    q_meas, q = result.trace["x_meas"][:, 0], result.trace["x"][:, 0]
    np.testing.assert_array_equal(q_meas, res * np.round(q_meas / res))
    assert np.abs(q_meas - q).max() <= res / 2 + 1e-15
    assert np.unique(q_meas).size < np.unique(q).size / 5  # it holds between counts
    np.testing.assert_array_equal(result.trace["x_meas"][:, 1], result.trace["x"][:, 1])


def test_the_difference_velocity_is_the_backward_difference_of_the_measured_positions():
    ov = [SHORT, "sensing.quantization=0.0001", "sensing.velocity=difference"]
    _, result, _ = quiet("cart_ism_mpc", ov)
    xm = result.trace["x_meas"]
    np.testing.assert_array_equal(xm[1:, 1], (xm[1:, 0] - xm[:-1, 0]) / DT)
    assert xm[0, 1] == 1.7  # the estimator's first value: the initial velocity


def test_the_filtered_velocity_is_the_first_order_low_pass_of_the_difference():
    tau = 0.004
    ov = [SHORT, "sensing.quantization=0.0001", "sensing.velocity=filtered",
          f"sensing.velocity_tau={tau}"]  # fmt: skip
    _, result, _ = quiet("cart_ism_mpc", ov)
    xm = result.trace["x_meas"]
    d = np.concatenate([[1.7], (xm[1:, 0] - xm[:-1, 0]) / DT])
    a = 1.0 - math.exp(-DT / tau)
    f = np.empty_like(d)
    f[0] = 1.7
    for i in range(1, len(d)):
        f[i] = f[i - 1] + a * (d[i] - f[i - 1])
    np.testing.assert_allclose(xm[:, 1], f, rtol=1e-12, atol=1e-12)
    # the filter takes most of the quantization's noise out of the raw difference
    raw = np.abs(np.diff(d)).sum()
    assert np.abs(np.diff(xm[:, 1])).sum() < 0.2 * raw


# --- delays ----------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 7])
def test_an_actuation_delay_of_k_steps_shifts_the_open_loop_step_response_by_k(k):
    _, ideal, _ = quiet("cart_ism_mpc", AT_REST, controller=Step())
    _, late, m = quiet("cart_ism_mpc", [*AT_REST, f"actuation.delay={k}"], controller=Step())
    np.testing.assert_array_equal(late.trace["x"][k:], ideal.trace["x"][:-k])
    assert np.all(late.trace["x"][: k + 1] == 0.0)
    np.testing.assert_array_equal(late.trace["u"][k:], ideal.trace["u"][:-k])
    assert np.all(late.trace["u"][:k] == 0.0)
    np.testing.assert_array_equal(late.trace["u_cmd"], ideal.trace["u_cmd"])  # as commanded
    assert m["actuation_delay_s"] == pytest.approx(k * DT)


@pytest.mark.parametrize("k", [1, 6])
def test_a_sensing_delay_of_k_steps_shows_the_controller_the_state_k_steps_old(k):
    step = Step()
    _, result, m = quiet("cart_ism_mpc", [*AT_REST, "sim.x0=[0.5, 0.0]",
                                          f"sensing.delay={k}"], controller=step)  # fmt: skip
    x, seen = result.trace["x"], np.array(step.seen)
    np.testing.assert_array_equal(seen[k:], x[:-k])
    np.testing.assert_array_equal(seen[:k], np.repeat(x[:1], k, axis=0))
    assert m["sensing_delay_s"] == pytest.approx(k * DT)
    assert m["measurement_error_max"] == [0.0, 0.0]  # exact, only late


def test_a_sensing_delay_shifts_the_closed_loops_view_too():
    _, result, _ = quiet("cart_multirate", [SHORT, "sensing.delay=4"])
    np.testing.assert_array_equal(result.trace["x_meas"][4:], result.trace["x"][:-4])


# --- the actuator's lag ----------------------------------------------------------------------


@pytest.mark.parametrize("command", [1.0, 5.0])
def test_the_lag_applies_the_first_order_response_to_the_saturated_command(command):
    tau = 0.004
    _, result, _ = quiet("cart_ism_mpc", [*AT_REST, f"actuation.lag={tau}"],
                         controller=Step(command))  # fmt: skip
    u = result.trace["u"][:-1, 0]  # the last row repeats the one before (no step follows)
    target = min(command, 2.0)  # the plant saturates the command at 2 N, then the lag acts
    t_end = DT * np.arange(1, len(u) + 1)  # the force of step i is the response at its end
    np.testing.assert_allclose(u, target * (1.0 - np.exp(-t_end / tau)), rtol=1e-12, atol=1e-15)
    i_tau = round(tau / DT) - 1
    assert u[i_tau] == pytest.approx(target * (1 - math.exp(-1)), rel=1e-12)  # 63 % at tau
    # an independent check: the ideal plant driven by that force follows the same states
    _, replayed, _ = quiet("cart_ism_mpc", AT_REST, controller=Replay(result.trace["u"]))
    np.testing.assert_allclose(replayed.trace["x"], result.trace["x"], rtol=0, atol=1e-12)


def test_the_lag_smooths_the_sign_isms_switching():
    ov = [SHORT, "ism.variant='sign'", "sim.x0=[0.1, 0.0]"]  # near the origin: it switches
    ideal = quiet("cart_ism_mpc", ov)[2]
    lagged = quiet("cart_ism_mpc", [*ov, "actuation.lag=0.002"])[2]
    assert lagged["u_tv_per_s"] < 0.5 * lagged["u_cmd_tv_per_s"]  # the actuator filters
    assert lagged["u_tv_per_s"] < 0.5 * ideal["u_tv_per_s"]


def _filter_model(tmp_path: Path, dyntype: str) -> Path:
    text = model_path("cart_spring_damper").read_text()
    motor = '<motor name="force" joint="slide" gear="1" ctrllimited="true" ctrlrange="-2 2"/>'
    assert motor in text
    general = (
        f'<general name="force" joint="slide" gear="1" ctrllimited="true" ctrlrange="-2 2" '
        f'dyntype="{dyntype}" dynprm="0.01" gainprm="1"/>'
    )
    path = tmp_path / f"cart_{dyntype}.xml"
    path.write_text(text.replace(motor, general))
    return path


def test_an_mjcf_with_filter_dynamics_is_accepted_as_lag_the_design_does_not_know(tmp_path):
    path = _filter_model(tmp_path, "filter")
    stack, result, m = quiet("cart_ism_mpc", [SHORT, f"plant.model='{path}'"])
    assert stack.actuation is not None and stack.actuation.lag.tolist() == [0.01]
    assert not np.allclose(result.trace["u"], result.trace["u_cmd"])
    row = m["assumption_report"]["delay"]
    assert row["true"] == pytest.approx(0.01) and row["within"] is False
    assert "assumption_violated" in m["status"]
    both = [SHORT, f"plant.model='{path}'", "actuation.lag=0.005"]
    with pytest.raises(ConfigError, match="already have first-order dynamics"):
        build(load_config("cart_ism_mpc", both))


def test_other_actuator_dynamics_are_still_refused(tmp_path):
    path = _filter_model(tmp_path, "integrator")
    with pytest.raises(ConfigError, match="must be a plain <motor>"):
        build(load_config("cart_ism_mpc", [SHORT, f"plant.model='{path}'"]))


# --- truth apart from belief, and the assumption report --------------------------------------

TRUTH = [
    "sensing.noise=0.003",
    "sensing.noise_kind='uniform'",
    "sensing.quantization=0.001",
    "sensing.velocity='filtered'",
    "sensing.velocity_tau=0.02",
    "sensing.delay=3",
    "actuation.delay=2",
    "actuation.lag=0.004",
]


@pytest.mark.parametrize("name", ["cart_ism_mpc", "arm_multirate"])
@pytest.mark.slow
def test_sensing_and_actuation_keys_leave_the_design_bit_identical(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shipped = build(load_config(name, ["sim.duration=0.2"]))
        changed = build(load_config(name, ["sim.duration=0.2", *TRUTH]))
    assert json.dumps(design_of(shipped), sort_keys=True) == json.dumps(
        design_of(changed), sort_keys=True
    )
    assert changed.sensing is not None and changed.actuation is not None


@pytest.mark.parametrize(
    ("truth", "assume", "inside"),
    [
        (["sensing.noise=0.001"], ["assume.noise=0.003"], True),  # 3 sigma
        (["sensing.noise=0.001"], ["assume.noise=0.0029"], False),
        (["sensing.noise=0.001", "sensing.noise_kind='uniform'"], ["assume.noise=0.001"], True),
        (["sensing.quantization=0.002"], ["assume.noise=[0.001, 0.0]"], True),  # res / 2
        (["sensing.quantization=0.002"], ["assume.noise=[0.0009, 0.0]"], False),
        ([], ["assume.noise=0.001"], True),
    ],
)
@pytest.mark.slow
def test_the_report_holds_the_sensors_error_bound_against_assume_noise(truth, assume, inside):
    _, _, m = quiet("cart_ism_mpc", [SHORT, *truth, *assume])
    row = m["assumption_report"]["noise"]
    assert row["within"] is inside
    if not inside:
        assert m["within_assumption"] is False
        assert "assumption_violated" in m["status"].split("+")


@pytest.mark.parametrize(
    ("truth", "delay", "inside"),
    [
        (["sensing.delay=2", "actuation.delay=2"], 0.002, True),  # 4 steps of 0.5 ms
        (["sensing.delay=2", "actuation.delay=2"], 0.0015, False),
        (["sensing.delay=2", "actuation.lag=0.001"], 0.002, True),  # the lag counts as tau
        (["actuation.lag=0.001"], 0.0009, False),
    ],
)
@pytest.mark.slow
def test_the_report_holds_the_total_delay_against_assume_delay(truth, delay, inside):
    _, _, m = quiet("cart_ism_mpc", [SHORT, *truth, f"assume.delay={delay}"])
    row = m["assumption_report"]["delay"]
    assert row["within"] is inside
    assert m["assumption_report"]["parameters"]["delay"]["bound"] == delay
    if not inside:
        assert m["status"] == "assumption_violated"


def test_a_difference_velocity_amplifies_the_quantization_in_the_error_bound():
    res = 0.0001
    ov = [SHORT, f"sensing.quantization={res}", "sensing.velocity=difference"]
    _, _, m = quiet("cart_ism_mpc", ov)
    bound = m["assumption_report"]["noise"]["true"]
    assert bound[0] == pytest.approx(res / 2)
    assert bound[1] > 2 * (res / 2) / DT  # two positions' errors over dt, and the truncation
    assert m["measurement_error_max"][1] <= bound[1]  # the bound holds on the run


def test_an_ideal_runs_report_has_no_sensing_rows():
    _, _, m = quiet("cart_ism_mpc", [SHORT])
    assert "noise" not in m["assumption_report"] and "delay" not in m["assumption_report"]
    assert "measurement_error_max" not in m and "u_cmd_tv_per_s" not in m


def _sensing_warnings(overrides):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run("cart_ism_mpc", [SHORT, *overrides])
    return [w for w in caught if "does not cover" in str(w.message)]


def test_declaring_noise_or_delay_warns_once_that_the_guarantee_does_not_cover_it():
    (only,) = _sensing_warnings(["assume.noise=0.001", "assume.delay=0.001"])
    assert only.category is DesignWarning and issubclass(only.category, RuntimeWarning)
    assert only.filename == __file__  # said at the caller's line (run above), not an internal one
    assert "assume.noise" in str(only.message) and "assume.delay = 0.001 s" in str(only.message)
    assert len(_sensing_warnings(["assume.delay=0.001"])) == 1
    assert _sensing_warnings(["sensing.noise=0.001"]) == []  # the truth alone: no claim made


# --- configuration ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("sensing.noise=-0.1", "sensing.noise must be >= 0, got -0.1"),
        ("sensing.noise_kind='laplace'", "sensing.noise_kind must be one of"),
        ("sensing.velocity=estimated", "sensing.velocity must be one of"),
        ("sensing.velocity_tau=0.02", "sensing.velocity_tau applies to sensing.velocity"),
        ("sensing.velocity_tau=0", "sensing.velocity_tau must be > 0"),
        ("sensing.delay=1.5", "sensing.delay must be an integer, got 1.5"),
        ("sensing.delay=-1", "sensing.delay must be a whole number of physics steps >= 0"),
        ("actuation.delay=-2", "actuation.delay must be a whole number of physics steps"),
        ("actuation.lag=-0.01", "actuation.lag must be >= 0"),
        ("sensing.resolution=0.1", "unknown key 'sensing.resolution'"),
        ("actuation.tau=0.1", "unknown key 'actuation.tau'"),
    ],
)
def test_bad_sensing_and_actuation_keys_are_refused_by_name(override, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        load_config("cart_ism_mpc", [override])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["sensing.noise=[0.1, 0.2, 0.3]"], "sensing.noise must have 1 or 2 entries"),
        (["sensing.quantization=[0.001, 0.001]"], "sensing.quantization must have 1 entry"),
        (["actuation.lag=[0.01, 0.01]"], "actuation.lag must have 1 entry"),
        (["sensing.noise=[0.01, 0.01]", "sensing.velocity=difference"], "give 0 for them"),
    ],
)
def test_per_channel_sizes_are_checked_at_build(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        build(load_config("cart_ism_mpc", [SHORT, *overrides]))


def test_a_bad_sensing_key_is_one_line_and_exit_2(capsys, tmp_path):
    from mpcism_mj.cli import main

    status = main(["run", "cart_ism_mpc", "--quiet", "--out", str(tmp_path / "r"),
                   "--set", "sensing.velocity_tau=0.02"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert status == 2 and len(err.splitlines()) == 1 and "sensing.velocity_tau" in err
    assert not (tmp_path / "r").exists()


# --- the realism table -----------------------------------------------------------------------


def test_the_sweeps_delays_are_the_same_seconds_on_both_plants():
    from mpcism_mj.realism import PHYSICS_DT, settings

    for plant in ("cart", "arm"):
        delays = [s for s in settings(plant, PHYSICS_DT[plant]) if s.kind == "delay"]
        steps = [int(s.overrides[0].split("=")[1]) for s in delays]
        assert [k * PHYSICS_DT[plant] for k in steps] == pytest.approx([s.level for s in delays])


@pytest.mark.slow
def test_the_realism_command_makes_its_tables_and_figure(tmp_path):
    out = tmp_path / "realism"
    done = subprocess.run(
        [sys.executable, "-m", "mpcism_mj.realism", "--quick", "--plants", "cart",
         "--workers", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    text = (out / "realism.md").read_text()
    assert text.startswith("`python -m mpcism_mj.realism --quick --plants cart")
    variants = ("sign ISM", "boundary ISM", "filtered ISM", "discrete ISM (d_hat)", "MPC, no ISM")
    header = "| setting | " + " | ".join(variants) + " |"
    assert text.count(header) == 5  # accuracy, deviation, chattering, peak, alarms
    kinds = ("ideal", "noise", "quantization", "encoder", "sensing delay", "actuation delay",
             "actuator lag")  # fmt: skip
    table = text.split(header)[1].split("\n\n")[0].strip().splitlines()[1:]
    assert [row.split(" | ")[0].lstrip("| ").split(" ")[0] for row in table] == [
        k.split(" ")[0] for k in kinds
    ]
    rows = json.loads((out / "realism.json").read_text())
    assert len(rows) == 7 * 5
    assert {"accuracy", "u_tv_per_s", "peak_u", "mpc_residual_periods_above"} <= set(rows[0])
    assert (out / "realism.png").stat().st_size > 10_000
