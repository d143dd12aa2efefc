"""The heap model as a py-pde PDE: state, right-hand side (numpy or compiled) and Jacobian pattern."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from pde import CartesianGrid, FieldCollection, ScalarField
from pde.pdes.base import PDEBase

from ...model.heap import STATE_FIELDS, HeapModel
from ...numerics.jacobian import jacobian_sparsity

if TYPE_CHECKING:
    from numpy.typing import NDArray

__all__ = ["HeapPDE"]


class HeapPDE(PDEBase):
    """py-pde face of a :class:`HeapModel`: a PDE over a FieldCollection (height, energy, slope_variable).

    py-pde's numpy backend calls :meth:`evolution_rate`; its numba backend
    compiles :meth:`make_evolution_rate`.
    """

    explicit_time_dependence = True
    complex_valued = False

    def __init__(self, model: HeapModel) -> None:
        super().__init__()
        self.model = model

    def make_state(self, data: NDArray[np.float64] | None = None) -> Any:
        """A py-pde FieldCollection holding the model state (the initial state by default)."""
        grid = CartesianGrid([(0.0, self.model.domain.length)], self.model.domain.n)
        values = self.model.initial_state() if data is None else data
        return FieldCollection([ScalarField(grid, values[i], label=name) for i, name in enumerate(STATE_FIELDS)])

    def evolution_rate(self, state: Any, t: float = 0.0) -> Any:
        rate = state.copy()
        rate.data[:] = self.model.evolution_rate(state.data, t)
        return rate

    def jacobian_sparsity(self) -> Any:
        """Structural nonzeros of the Jacobian, for implicit steppers (numerics.jacobian.jacobian_sparsity)."""
        return jacobian_sparsity(self.model)

    def make_evolution_rate(self, state: Any, backend: Any) -> Any:
        if getattr(backend, "name", str(backend)) == "numba":
            return self.model.make_evolution_rate()
        model = self.model

        def rhs(state_data: NDArray[np.float64], t: float) -> NDArray[np.float64]:
            return model.evolution_rate(state_data, t)

        return rhs
