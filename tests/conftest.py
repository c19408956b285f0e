import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mpcism_mj import _memo
from mpcism_mj.control.mpc import MPCDesign, MPCProblem, design_mpc
from mpcism_mj.nominal import NominalModel
from mpcism_mj.resources import model_path

DATA = Path(__file__).parent / "data"
CART = model_path("cart_spring_damper")
X0 = np.array([-2.2, 1.7])
# |u_MPC| <= 1 (u_bar - U_max), |x_i| <= 3: the paper's boxes as (rows, [lo, hi]).
U_BOX = np.array([[-1.0, 1.0]])
X_BOX = np.array([[-3.0, 3.0], [-3.0, 3.0]])


@pytest.fixture(autouse=True)
def _fresh_design_memo():
    """Each test starts with the design's memo empty (``mpcism_mj._memo``): a test that
    patches a design function (the mutation tests) sees its patch at its first build."""
    _memo.clear()


@pytest.fixture(scope="session")
def cart_nominal() -> NominalModel:
    return NominalModel(CART)


@pytest.fixture(scope="module")
def design(cart_nominal) -> MPCDesign:
    """The paper's FHOCP: T = 0.2 s, Q = I, R = 1, N = 3, u_bar_MPC = 1, |x| <= 3, gamma 0.004."""
    return design_mpc(paper_problem(cart_nominal))


def paper_problem(cart_nominal, **changes) -> MPCProblem:
    """The paper's FHOCP's inputs (the ``design`` fixture's), with ``changes`` to fields."""
    problem = MPCProblem(
        A_c=cart_nominal.A,
        B_c=cart_nominal.B0,
        period=0.2,
        Q=np.eye(2),
        R=np.eye(1),
        horizon=3,
        u_bounds=U_BOX,
        x_bounds=X_BOX,
        gamma=0.004,
    )
    return dataclasses.replace(problem, **changes)
