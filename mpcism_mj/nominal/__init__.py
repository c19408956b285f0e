"""Nominal models (2): Pinocchio built from the plant's MJCF, and its linear maps."""

from mpcism_mj.nominal.linear import zoh
from mpcism_mj.nominal.pinocchio_model import NominalModel

__all__ = ["NominalModel", "zoh"]
