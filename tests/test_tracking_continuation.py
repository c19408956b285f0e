"""Tracking without a terminal set: is following the reference a feasible continuation?
(issue 17, docs/guarantees.md section 8).

``control.reference.continuation_margins`` says, for every period a plan may append, how far
the reference and its feedforward lie inside what that step needs; metrics.json reports it
(``reference_state_margin``, ``reference_input_margin``, ``reference_feasible_continuation``
and, when it fails, the ``reference.*`` key that sets the offending value). Held here to an
independent rollout: the QP's own reference windows (``schemes.common.reference_window``),
followed from every corner of the deviation a period can leave, on the design's boxes.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

from mpcism_mj import build, load_config
from mpcism_mj.running.metrics import _continuation
from mpcism_mj.schemes.common import reference_window


def _stack(name: str, overrides=()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return build(load_config(name, list(overrides)))


def _worst_rollout(stack) -> float:
    """The smallest margin, over every MPC instant of the run and every corner e of the
    one-period deviation (|e_j| <= gamma_j), of the nominal that follows the window's
    feedforward from x_ref_0 + e to the boxes X_1 .. X_N and of u_ref to the input box
    (negative: some instant leaves)."""
    controller = getattr(stack.controller, "inner", stack.controller)  # behind the inner loop
    mpc = controller.supervisor.mpc
    d = mpc.design
    gamma = np.asarray(d.gamma) * np.ones(d.A_d.shape[0])
    corners = np.array(list(itertools.product(*[(-g, g) for g in gamma])))  # (2^n, n)
    sched = stack.schedule
    worst = np.inf
    for i in range(0, sched.n_steps + 1, sched.mpc_every):
        x_ref, u_ref = reference_window(controller.parts, mpc, i * sched.dt, d.period)
        worst = min(worst, float(np.min(u_ref - d.u_bounds[:, 0])))
        worst = min(worst, float(np.min(d.u_bounds[:, 1] - u_ref)))
        x = x_ref[0] + corners
        for k in range(d.horizon):
            x = x @ d.A_d.T + u_ref[k] @ d.B_d.T
            lo, hi = d.x_box(k + 1)
            worst = min(worst, float(np.min(x - lo)), float(np.min(hi - x)))
    return worst


@pytest.mark.parametrize("name", ["arm_tracking", "arm_event_triggered"])
def test_following_the_reference_is_a_feasible_continuation_on_the_arm(name):
    stack = _stack(name)
    out = _continuation(stack)
    assert out["reference_feasible_continuation"]
    state = np.array(out["reference_state_margin"])
    assert np.all(state > 0.05), state  # measured [0.834, 1.195, 0.260, 0.071]
    assert np.all(np.array(out["reference_input_margin"]) > 10.0)  # [15.67, 19.29] rad/s^2
    # The rollout from every corner of the deviation stays inside by as much: it follows
    # the feedforward over all N steps, so it adds up the residual e_ff the argument takes
    # once (below 1e-5 rad here: measured 3e-7 less, on the elbow velocity's 0.071).
    assert _worst_rollout(stack) >= state.min() - 1e-5


def test_a_reference_too_fast_for_the_tightened_box_is_no_feasible_continuation():
    # arm_sinusoid: inside the true velocity box (the build's check) but not inside the
    # tightened one: the velocities leave it by 0.029 and 0.094 rad/s
    stack = _stack("arm_sinusoid")
    out = _continuation(stack)
    assert not out["reference_feasible_continuation"]
    state = np.array(out["reference_state_margin"])
    assert state[0] > 0 and state[1] > 0 and state[2] < -0.02 and state[3] < -0.09, state
    assert out["reference_continuation_key"] == "reference.frequency"
    assert _worst_rollout(stack) < 0  # the rollout leaves too
    # a slower sinusoid is one: the key names what to change
    slower = _continuation(_stack("arm_sinusoid", ["reference.frequency=[0.35, 0.35]"]))
    assert slower["reference_feasible_continuation"], slower


def test_regulation_and_terminal_sets_report_nothing():
    assert _continuation(_stack("cart_ism_mpc", ["sim.duration=0.2"])) == {}
