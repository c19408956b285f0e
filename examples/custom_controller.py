"""A user's controller on the paper's cart: a PD law u = sat(-kp x1 - kd x2, 2 N).

Runs it on ``cart_ism_mpc``'s scenario (x0 = [-2.2, 1.7], |x_i| <= 3, |u| <= 2 N, W_m sin(x2)
and w_u, seed 0) via ``controller=``, and the shipped MPC/ISM on the same file and seed, and
prints x_RMS, max |u|, the constraint violations and the chattering u_tv_per_s (the total
variation of the applied input per second). ``python examples/custom_controller.py``
"""

from typing import Any

import numpy as np

import mpcism_mj


class PD(mpcism_mj.SimpleController):
    """u = clip(-kp x1 - kd x2, -u_max, u_max) [N], evaluated at every physics step."""

    def __init__(self, kp: float = 3.0, kd: float = 2.0, u_max: float = 2.0) -> None:
        super().__init__(m=1)
        self.kp, self.kd, self.u_max = kp, kd, u_max

    def law(self, t: float, x: np.ndarray) -> np.ndarray:
        return np.clip([-self.kp * x[0] - self.kd * x[1]], -self.u_max, self.u_max)


def main(overrides: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """The metrics of both runs: {"pd": ..., "mpc_ism": ...}."""
    out = {
        "pd": mpcism_mj.run("cart_ism_mpc", overrides, controller=PD())[2],
        "mpc_ism": mpcism_mj.run("cart_ism_mpc", overrides)[2],
    }
    print(f"{'controller':<10} {'x_RMS':>8} {'max|u| [N]':>10} {'violations':>10}  u_tv [N/s]")
    for name, m in out.items():
        violations = m["state_violation_steps"] + m["input_violation_steps"]
        print(f"{name:<10} {m['x_rms']:8.4f} {m['max_abs_u']:10.3f} {violations:10d} "
              f"{m['u_tv_per_s']:10.2f}")  # fmt: skip
    return out


if __name__ == "__main__":
    main()
