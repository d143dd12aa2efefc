"""The model's mathematics: the grid, the processes and their kernels, the heap model and the steady model.

Knows the scene layer only.
"""

from .finite_mobility import FiniteMobilitySteady, finite_mobility_height
from .grid import CellGrid
from .heap import STATE_FIELDS, Domain, HeapModel
from .steady import EnergyJumpModel, SteadyModel, steady_model
from .validity import ModelValidityWarning, jump_law_validity

__all__ = [
    "STATE_FIELDS",
    "CellGrid",
    "Domain",
    "EnergyJumpModel",
    "FiniteMobilitySteady",
    "HeapModel",
    "ModelValidityWarning",
    "SteadyModel",
    "finite_mobility_height",
    "jump_law_validity",
    "steady_model",
]
