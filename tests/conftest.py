from pathlib import Path

import numpy as np
import pytest

from mpcism_mj.nominal import NominalModel
from mpcism_mj.resources import model_path

DATA = Path(__file__).parent / "data"
CART = model_path("cart_spring_damper")
X0 = np.array([-2.2, 1.7])


@pytest.fixture(scope="session")
def cart_nominal() -> NominalModel:
    return NominalModel(CART)
