"""Default scenarios of the shipped plants, registered by MJCF name (``SCENARIOS``).

A controller file for one of these plants needs to give only what differs. The values are
dotted keys; a file's own values always win (``mpcism_mj.config.with_scenario``).
"""

from mpcism_mj.registry import SCENARIOS

# The paper's Sec. 7 example: x(0) = [-2.2, 1.7], |x_i| <= 3, |u| <= 2 N, G = [m1, 1] = [1, 1],
# Q = I2, R = 1, U_max = 1 N, T = 0.2 s, N = 3, and what its design assumes of w.
SCENARIOS.add("cart_spring_damper")(
    {
        "sim.x0": [-2.2, 1.7],
        "constraints.x_max": [3.0, 3.0],
        "constraints.u_max": 2.0,
        "ism.G": [1.0, 1.0],
        "ism.Umax": 1.0,
        "mpc.Q": [[1.0, 0.0], [0.0, 1.0]],
        "mpc.R": [[1.0]],
        # the design's belief of Sec. 7: |w_m| <= W_m = 1 N, w_m = W_m sin(x2), |w_u| <= 0.02
        "assume.matched_amplitude": 1.0,
        "assume.matched_kind": "paper",
        "assume.unmatched_bound": 0.02,
        "assume.frictionloss": 0.0,
        "assume.damping": 0.0,
    }
)

# Two carts coupled by a spring, each with its own motor (models/two_carts.xml).
SCENARIOS.add("two_carts")(
    {
        "sim.x0": [-1.5, 1.0, 0.8, -0.5],
        "constraints.x_max": [2.5, 2.5, 2.5, 2.5],
        "ism.Umax": 1.0,
    }
)

# The planar arms (models/planar_arm.xml, planar_arm3.xml; docs/manipulator.md): the
# inverse-dynamics inner loop, so the schemes see the decoupled double integrators; the joint
# ranges of the MJCF and velocity bounds; the MPC of Ferrara, Incremona & Magni 2013 at 50 Hz
# with horizon 10, tracking (no terminal set around the origin).
SCENARIOS.add("planar_arm")(
    {
        "inner_loop.kind": "inverse_dynamics",
        "constraints.x_max": [1.6, 2.2, 2.0, 2.5],
        "rates.mpc_period": 0.02,
        "mpc.horizon": 10,
        "mpc.terminal": "none",
        "mpc.Q": [[1e4, 0, 0, 0], [0, 1e4, 0, 0], [0, 0, 10.0, 0], [0, 0, 0, 10.0]],
        "mpc.R": [[1.0, 0.0], [0.0, 1.0]],
        "ism.Umax": [17.0, 30.0],
    }
)
SCENARIOS.add("planar_arm3")(
    {
        "inner_loop.kind": "inverse_dynamics",
        "constraints.x_max": [1.6, 2.2, 2.2, 2.0, 2.5, 3.0],
        "rates.mpc_period": 0.02,
        "mpc.horizon": 10,
        "mpc.terminal": "none",
    }
)

# The Franka Emika Panda (models/panda.xml, 7 joints; docs/manipulator.md): its position
# servos become torque motors with their forcerange (87 N m on joints 1-4, 12 N m on 5-7) as
# the limits, the inverse-dynamics inner loop makes it seven double integrators, the MPC of
# the planar arms at 50 Hz with horizon 10 tracks. The joint box is the file's: the Panda's
# ranges are wider than any point-to-point move needs, and the design's bounds are maxima
# over a grid of the box with 3 points per joint (3^7 = 2187 states).
_PANDA_N = 14
SCENARIOS.add("panda")(
    {
        "plant.actuation": "torque",
        "inner_loop.kind": "inverse_dynamics",
        "inner_loop.grid": 3,
        "rates.mpc_period": 0.02,
        "mpc.horizon": 10,
        "mpc.terminal": "none",
        "mpc.tightening": "box",
        "mpc.Q": [
            [(1e4 if i < 7 else 10.0) if i == j else 0.0 for j in range(_PANDA_N)]
            for i in range(_PANDA_N)
        ],
        "mpc.R": [[1.0 if i == j else 0.0 for j in range(7)] for i in range(7)],
    }
)
