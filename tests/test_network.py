"""The network links and what the plant side does when packets are late or lost."""

from types import SimpleNamespace

import numpy as np
import pytest

from mpcism_mj import config, run
from mpcism_mj.errors import ConfigError
from mpcism_mj.running.build import build
from mpcism_mj.schemes.network import NEVER, Channel, delay_steps
from mpcism_mj.schemes.smart_actuator import AUX, SmartActuator
from mpcism_mj.schemes.smart_sensor import SmartSensor

ET = "cart_event_triggered"


def test_fixed_delay_arrives_that_many_steps_later():
    link = Channel("state", 3, 3, 0.0, np.random.default_rng(0))
    link.send(10, "a")
    assert link.next_arrival == 13
    assert link.receive(12) == []
    assert link.receive(13) == ["a"]
    assert link.next_arrival == NEVER
    assert link.counters() == {
        "state_packets_sent": 1, "state_packets_lost": 0, "state_packets_delivered": 1,
    }  # fmt: skip


def test_zero_delay_arrives_in_the_same_step():
    link = Channel("plan", 0, 0, 0.0, np.random.default_rng(0))
    link.send(7, "p")
    assert link.receive(7) == ["p"]


def test_loss_probability_one_loses_all_and_zero_none():
    lossy = Channel("state", 0, 0, 1.0, np.random.default_rng(0))
    ideal = Channel("state", 0, 0, 0.0, np.random.default_rng(0))
    for i in range(100):
        lossy.send(i, i)
        ideal.send(i, i)
    assert lossy.receive(1000) == [] and lossy.lost == 100
    assert ideal.receive(1000) == list(range(100)) and ideal.lost == 0


def test_random_loss_rate_and_whole_step_delays_in_range():
    link = Channel("state", 2, 6, 0.2, np.random.default_rng(3))
    delays = []
    for i in range(0, 20000, 10):
        link.send(i, i)
        if link.next_arrival != NEVER:  # not lost
            delays.append(link.next_arrival - i)
        assert link.receive(i + 6) in ([], [i])
        assert link.next_arrival == NEVER
    assert link.lost + link.delivered == link.sent == 2000
    assert len(delays) == link.delivered
    assert 0.17 < link.lost / link.sent < 0.23
    assert all(isinstance(d, int) for d in delays)
    assert sorted(set(delays)) == [2, 3, 4, 5, 6]


def test_delays_must_be_whole_physics_steps():
    assert delay_steps("network.state_delay", 0.0105, 5e-4) == 21
    with pytest.raises(ConfigError, match=r"network\.plan_delay = 0.0003 s must be a whole"):
        delay_steps("network.plan_delay", 0.0003, 5e-4)


def test_the_network_stream_leaves_the_plants_disturbances_alone():
    ideal = build(config.load(ET))
    lossy = build(config.load(ET, ["network.state_loss=0.5", "network.delay='uniform'",
                                   "network.plan_delay_max=0.01"]))  # fmt: skip
    noise = [next(d.steps for d in s.plant.disturbances.items if d.name == "unmatched")
             for s in (ideal, lossy)]  # fmt: skip
    np.testing.assert_array_equal(noise[0], noise[1])


@pytest.mark.slow
def test_delayed_plan_is_entered_at_the_element_that_covers_its_arrival():
    # 10 ms + 15 ms: every plan reaches the actuator 50 steps after its state was measured.
    stack, result, m = run(ET, ["network.state_delay=0.01", "network.plan_delay=0.015"])
    assert m["max_state_violation"] == 0.0 and m["mpc_fallbacks"] == 0
    tr = result.trace
    every, delay = stack.schedule.mpc_every, 50
    updates = np.flatnonzero(tr["update"])
    assert m["plan_packets_delivered"] == len(updates) >= 2
    for i_j in updates:
        arrival = i_j + delay
        first = (i_j // every + 1) * every
        # Until the plan arrives the actuator keeps what it had (the auxiliary law here).
        before = tr["mpc_source"][i_j:arrival]
        assert np.all(before == tr["mpc_source"][i_j - 1 if i_j else 0])
        expected = 0 if arrival < first else 1 + (arrival - first) // every
        assert tr["mpc_source"][arrival] == expected
    # While the state is in flight the sensor checks against its candidate copy from x(t_j).
    i_j = updates[1]
    np.testing.assert_array_equal(tr["x_nom"][i_j], tr["x"][i_j])
    flight = slice(i_j + 1, i_j + delay)
    assert np.all(tr["trigger_error"][flight] <= tr["threshold"][flight])


@pytest.mark.slow
def test_all_plans_lost_the_actuator_stays_on_the_auxiliary_law_and_the_sensor_retries():
    _, result, m = run(ET, ["network.plan_loss=1.0", "network.plan_delay=0.005"])
    tr = result.trace
    assert m["plan_packets_delivered"] == 0
    assert np.all(tr["mpc_source"] == AUX)
    assert m["plan_packets_lost"] == m["n_up"]
    assert m["n_up"] - 1 <= m["sensor_timeouts"] <= m["n_up"]  # the last may still be waiting
    # The actuator's copy was never reset, so the sensor keeps finding (29) violated again:
    # after each timeout (10 steps) it checks against the copy the actuator really uses.
    steps = np.flatnonzero(tr["update"])
    assert len(steps) > 100
    assert np.diff(steps).min() == 11  # one round trip, then the next check
    assert m["max_state_violation"] == 0.0


@pytest.mark.slow
def test_periodic_mode_skips_an_instant_while_a_state_is_in_flight():
    # Round trip 0.3 s > T = 0.2 s: every other MPC instant finds a packet in flight.
    _, _, m = run(ET, ["trigger.enabled=false", "network.state_delay=0.1",
                       "network.plan_delay=0.2"])  # fmt: skip
    assert m["sensor_suppressed"] > 0
    assert m["n_up"] + m["sensor_suppressed"] == 51
    assert m["sensor_timeouts"] == 0


@pytest.mark.slow
def test_random_network_is_reproducible_from_the_seed():
    faults = ["network.state_loss=0.3", "network.plan_loss=0.3", "network.delay='uniform'",
              "network.state_delay_max=0.02", "network.plan_delay_max=0.02",
              "trigger.enabled=false"]  # fmt: skip
    _, a, ma = run(ET, ["sim.seed=2", *faults])
    _, b, mb = run(ET, ["sim.seed=2", *faults])
    _, _, mc = run(ET, ["sim.seed=3", *faults])
    np.testing.assert_array_equal(a.trace["x"], b.trace["x"])
    assert ma["state_packets_lost"] == mb["state_packets_lost"]
    lost = ("state_packets_lost", "plan_packets_lost")
    assert [ma[k] for k in lost] != [mc[k] for k in lost]


def test_actuator_enters_a_late_plan_at_the_right_element_or_the_auxiliary_law():
    design = SimpleNamespace(K=np.array([[0.5, 1.0]]), u_bounds=np.array([[-1.0, 1.0]]), horizon=3)
    act = SmartActuator(design, 400)

    def copy(c1, c2):  # the sensor's confirmed copy, which the actuator reads
        return SimpleNamespace(confirmed=np.array([c1, c2]))

    act.start(copy(0.2, -0.1))  # no plan yet: the auxiliary law on x_hat(0), held to t = T
    assert (act.element, act.next_switch) == (AUX, 400)
    assert act.u_mpc == pytest.approx(-(0.5 * 0.2 - 1.0 * 0.1))
    plan = (0.1, 0.2, 0.3)  # sent for a state at step 100: t_kj = 400
    act.deliver(150, 400, plan, copy(0.0, 0.0))  # on time: u_0 until t_kj
    assert (act.element, act.u_mpc, act.next_switch) == (0, 0.1, 400)
    act.deliver(650, 400, plan, copy(0.0, 0.0))  # 550 steps late: inside u_1's period
    assert (act.element, act.u_mpc, act.next_switch) == (1, 0.2, 800)
    act.advance(800, copy(0.0, 0.0))
    assert (act.element, act.u_mpc, act.next_switch) == (2, 0.3, 1200)
    act.advance(1200, copy(4.0, 0.0))  # horizon over: -K x_hat(t_k), clipped to u_bar
    assert (act.element, act.u_mpc, act.next_switch) == (AUX, -1.0, 1600)
    act.deliver(1300, 400, plan, copy(0.2, 0.0))  # its horizon already over: auxiliary law now
    assert (act.element, act.next_switch) == (AUX, 1600)
    assert act.u_mpc == pytest.approx(-0.1)


def test_sensor_candidate_copy_is_confirmed_by_the_plan_or_dropped_at_the_timeout():
    A, B = np.array([[0.0, 1.0], [-0.33, -1.1]]), np.array([[0.0], [1.0]])
    sensor = SmartSensor(A, B, 5e-4, 0.5, 0.05, 1, 0, round_trip=10)
    sensor.reset(np.array([1.0, 0.0]), 100)
    assert sensor.check(0, np.array([1.0, 0.0]))  # t = 0 is always sent
    assert sensor.pending == 0 and sensor.deadline == 10
    assert sensor.acknowledge(0) and sensor.pending == -1
    assert not sensor.check(1, np.array([1.0, 0.0]))
    assert sensor.check(
        2, np.array([3.0, 0.0])
    )  # |e| ~ 2 > 0.5 * 3: sent; the candidate starts at x
    assert sensor.candidate.tolist() == [3.0, 0.0]
    assert abs(sensor.confirmed[0] - 1.0) < 1e-3  # the confirmed (actuator's) copy is untouched
    assert not sensor.check(
        3, np.array([3.0, 0.0])
    )  # checked against the candidate: nothing to send
    assert not sensor.acknowledge(1)  # a plan for another state confirms nothing
    sensor.expire()  # lost: back to the confirmed copy, which (29) now finds violated
    assert sensor.timeouts == 1 and sensor.pending == -1
    assert sensor.check(4, np.array([3.0, 0.0]))


@pytest.mark.parametrize(
    "overrides, within",
    [
        ([], True),
        (["network.state_loss=0.1"], False),
        (["network.delay='uniform'", "network.plan_delay_max=0.005"], False),
    ],
)
def test_a_lossy_or_delayed_network_is_outside_the_assumption(overrides, within):
    # A4 of docs/guarantees.md: the guarantee assumes an ideal network
    _, _, m = run("cart_event_triggered", ["sim.duration=0.3", *overrides])
    row = m["assumption_report"]["network"]
    assert row["bound"] == [0.0, 0.0, 0.0, 0.0]
    assert row["within"] is within and m["within_assumption"] is within
    if not within:
        assert "assumption_violated" in m["status"]
