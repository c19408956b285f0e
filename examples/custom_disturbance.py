"""A user's matched disturbance: a 0.8 N force pulse on the cart from t = 4 s to 4.5 s.

Runs ``cart_ism_mpc`` (its W_m sin(x2) and w_u stay on, same seed) without and with the pulse,
ISM on and off (``--set ism.enabled=false``): x_RMS, ``max_dev_nominal``, the constraints and
the pulse's own effect max |x_pulse - x_no_pulse| (without the ISM, max_dev_nominal is W_m
sin(x2)'s drift, before the pulse). The design is told of the pulse in ``[assume]``
(``assume.matched_amplitude = 1.8``: W_m and the pulse); W_m + 0.8 N exceeds the ISM's U_max =
1 N, for which the robust design finds no robust terminal set (docs/guarantees.md): the runs
use the nominal design (``mpc.design = 'nominal'``). ``python examples/custom_disturbance.py``
"""

from typing import Any

import numpy as np

import mpcism_mj


class Pulse(mpcism_mj.MatchedForce):
    """w_m = amplitude [N] for start <= t < stop [s], else 0, on every input."""

    def __init__(self, amplitude: float = 0.8, start: float = 4.0, stop: float = 4.5) -> None:
        self.amplitude, self.start, self.stop = amplitude, start, stop

    def force(self, t: float, x: np.ndarray) -> np.ndarray:
        return np.full(self.plant.nu, self.amplitude if self.start <= t < self.stop else 0.0)

    def bounds(self) -> mpcism_mj.Bounds:  # what it keeps: held against [assume] every run
        nu, nq = self.plant.nu, self.plant.nq
        return mpcism_mj.Bounds(matched=np.full(nu, self.amplitude), unmatched=np.zeros(nq))


def main() -> dict[str, Any]:
    out: dict[str, Any] = {}
    print(f"{'run':<16} {'x_RMS':>8} {'max_dev_nominal':>16} {'constraints':>12} pulse effect")
    # the pulse exceeds what the robust design can cover; the design is told of it
    nominal = ["mpc.design='nominal'", "assume.matched_amplitude=1.8"]
    for ism, overrides in (("ism_on", nominal), ("ism_off", [*nominal, "ism.enabled=false"])):
        x = {}
        for key, extra in ((f"{ism}_no_pulse", None), (f"{ism}_pulse", [Pulse()])):
            _, result, m = mpcism_mj.run("cart_ism_mpc", overrides, extra_disturbances=extra)
            x[key] = result.trace["x"]
            held = m["status"] == "ok" and m["state_violation_steps"] == 0
            out[key] = {"x_rms": m["x_rms"], "max_dev_nominal": m["max_dev_nominal"],
                        "constraints_held": held and m["input_violation_steps"] == 0}  # fmt: skip
        effect = float(np.abs(x[f"{ism}_pulse"] - x[f"{ism}_no_pulse"]).max())
        out[f"{ism}_pulse"]["pulse_effect"] = effect
        for key, r in ((k, out[k]) for k in x):
            cell = f"{r['pulse_effect']:12.6f}" if "pulse_effect" in r else ""
            held = "held" if r["constraints_held"] else "VIOLATED"
            row = f"{key:<16} {r['x_rms']:8.5f} {r['max_dev_nominal']:16.6f} {held:>12} {cell}"
            print(row.rstrip())
    ratio = out["ism_off_pulse"]["pulse_effect"] / out["ism_on_pulse"]["pulse_effect"]
    out["pulse_effect_ratio"] = ratio
    print(f"the ISM makes the pulse's effect on x {ratio:.0f}x smaller")
    return out


if __name__ == "__main__":
    main()
