"""High-level MPC: the discrete-time FHOCP (28) on the nominal model, as a CasADi QP.

The public face of three modules, one job each:

* ``control.mpc_design``: the design, done once (``design_mpc`` of an ``MPCProblem``): the
  ZOH maps, the DARE / LQR (33)-(34), the input bounds (18), the tightened state
  constraints (15) with the radii (23)/(27), the terminal set (polytope, or the ellipsoid
  (19)), all in an ``MPCDesign``;
* ``control.mpc_solver``: the solve at every MPC instant (``LinearMPC.solve``), the
  condensed QP built once with CasADi ``conic`` (DAQP, OSQP, ...), the first step's map an
  input of the build (asynchronous MPC, Sec. 6.2), a solver's failure raised as
  ``SolverError``;
* ``control.mpc_separable``: a separable FHOCP solved as its independent parts
  (``SeparableMPC``), and ``make_mpc``, which picks the solver for a design.

Every name is importable from here, as before the split. ``residual_bound`` lives in
``control.guarantees`` (the design imports the guarantees, never the reverse) and is
re-exported here for the modules that imported it from this one.
"""

from __future__ import annotations

from mpcism_mj.control.guarantees import residual_bound
from mpcism_mj.control.mpc_design import (
    MPCDesign,
    MPCProblem,
    box_radii,
    design_mpc,
    dlqr,
    ellipsoid_level,
    maximal_admissible_set,
    tightening_radii,
)
from mpcism_mj.control.mpc_separable import (
    SEPARATE_ABOVE,
    SeparableMPC,
    blocks,
    make_mpc,
    sub_design,
)
from mpcism_mj.control.mpc_solver import LinearMPC, MPCSolution

__all__ = [
    "SEPARATE_ABOVE",
    "LinearMPC",
    "MPCDesign",
    "MPCProblem",
    "MPCSolution",
    "SeparableMPC",
    "blocks",
    "box_radii",
    "design_mpc",
    "dlqr",
    "ellipsoid_level",
    "make_mpc",
    "maximal_admissible_set",
    "residual_bound",
    "sub_design",
    "tightening_radii",
]
