"""Why the plain sign ISM tracks worse on the arm (docs/manipulator.md, "Decision (ISM variant)").

Three runs of ``arm_tracking``: the filtered ISM, the sign ISM, and the sign ISM with an MPC
period of an odd number of physics steps. Each prints the tracking error against the
reference (RMS and mean) and how far the plant stays from the nominal trajectory, per joint.
"""

import numpy as np

from mpcism_mj import run

CASES = [
    ("filtered, 20 ms MPC", ["ism.variant='filtered'", "sim.duration=4.2"]),
    ("sign, 20 ms MPC", ["ism.variant='sign'", "sim.duration=4.2"]),
    ("sign, 21 ms MPC", ["ism.variant='sign'", "rates.mpc_period=0.021", "sim.duration=4.2"]),
]
print("case | RMS x - x_ref [mrad] | mean x - x_ref [mrad] | RMS x - x_nom [mrad]")
for label, overrides in CASES:
    _, result, _ = run("arm_tracking", overrides)
    trace = result.trace
    error = (trace["x"][:, :2] - trace["x_ref"][:, :2]) * 1e3
    off_nominal = (trace["x"][:, :2] - trace["x_nom"][:, :2]) * 1e3

    def text(values):
        return " / ".join(f"{v:.2f}" for v in values)

    rms, mean = np.sqrt((error**2).mean(0)), error.mean(0)
    print(f"{label} | {text(rms)} | {text(mean)} | {text(np.sqrt((off_nominal**2).mean(0)))}")
