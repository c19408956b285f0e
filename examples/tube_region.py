"""The region of attraction over a fixed grid: the ISM scheme's MPC against tube MPC.

    python examples/tube_region.py                  # the paper's cart, 41 x 41 starts
    python examples/tube_region.py two_carts 7      # the two-cart plant, 7^4 starts
    python examples/tube_region.py arm 7            # the arm regulated to q = 0, 7^4 starts

For each design on the same plant, bounds and grid: the share of the starts whose first FHOCP
is feasible (``mpcism_mj.control.region``): the robust MPC with the ISM (``ism_mpc``), the
same design with the ISM off, tube MPC (``tube_mpc``, z_0 = x_0) and tube MPC with z_0 free
in x_0 - F (Mayne et al. 2005; by LP, not run in closed loop; slow: one LP per start).
docs/tube.md gives the numbers.
"""

from __future__ import annotations

import sys
import time
import warnings

from mpcism_mj import ConfigError, build, load_config
from mpcism_mj.control.region import free_start_region, region_of_attraction, state_grid

ARM_GAIN = "tube.Q=[[1e5, 0, 0, 0], [0, 1e5, 0, 0], [0, 0, 1e4, 0], [0, 0, 0, 1e4]]"
PLANTS = {
    "cart": ("cart_ism_mpc", [], []),
    "two_carts": ("two_carts_ism_mpc", [], []),
    # the arm's grid for regulation: the robust terminal set needs a reference at the origin
    "arm": ("arm_tracking", ["reference.kind='none'", "mpc.terminal='polytope'"], [ARM_GAIN]),
}


def main(plant: str = "cart", points: int = 41) -> dict[str, float | str]:
    name, common, tube_extra = PLANTS[plant]
    cases = [
        ("MPC with ISM (ism_mpc)", []),
        ("the same MPC, ISM off", ["ism.enabled=false"]),
        ("tube MPC, z_0 = x_0 (tube_mpc)", ["scheme='tube_mpc'", *tube_extra]),
    ]
    out: dict[str, float | str] = {}
    grid = None
    for label, overrides in cases:
        try:
            stack = build(load_config(name, ["sim.duration=0.2", *common, *overrides]))
        except ConfigError as exc:
            out[label] = f"no design: {exc}"
            print(f"{label:<36} no design: {exc}")
            continue
        if grid is None:
            grid = state_grid(stack.x_bounds, points)
        region = region_of_attraction(stack, grid)
        out[label] = region.fraction
        print(f"{label:<36} {100 * region.fraction:6.2f} % of {len(grid)} starts")
        if overrides and overrides[0].startswith("scheme"):
            start = time.perf_counter()
            tube = getattr(stack.controller, "inner", stack.controller).tube
            free = free_start_region(tube, grid)
            label = "tube MPC, z_0 free (LP)"
            out[label] = free.fraction
            print(f"{label:<36} {100 * free.fraction:6.2f} % ({time.perf_counter() - start:.0f} s)")
    return out


if __name__ == "__main__":
    warnings.simplefilter("ignore", RuntimeWarning)
    args = sys.argv[1:]
    main(args[0] if args else "cart", int(args[1]) if len(args) > 1 else 41)
