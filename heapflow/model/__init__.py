"""The model's mathematics: the grid, the processes and their kernels, the heap model and the steady model.

Knows the scene layer only.
"""

from .grid import CellGrid
from .heap import STATE_FIELDS, Domain, HeapModel
from .steady import EnergyJumpModel, SteadyModel, steady_model

__all__ = ["STATE_FIELDS", "CellGrid", "Domain", "EnergyJumpModel", "HeapModel", "SteadyModel", "steady_model"]
