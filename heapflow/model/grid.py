"""The cell grid: cell-centred points across the Hele-Shaw cell.

``x`` runs from 0 (left wall) to ``cell.width`` (right wall); the ``nx`` points
sit at the centres of equal cells, ``x_i = (i + 1/2) dx`` with
``dx = width / nx``.  The source sits at the centre (``x_s = width / 2``) or
at the left wall (``x_s = 0``) and ``distance = |x - x_s|``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from ..scene import Scene

__all__ = ["CellGrid"]


@dataclass(frozen=True)
class CellGrid:
    """Cell-centred grid of ``nx`` cells over ``[0, width]`` with a source at ``source_x``."""

    width: float
    nx: int
    source_x: float

    @classmethod
    def from_scene(cls, scene: Scene) -> CellGrid:
        width = scene.cell.width
        source_x = 0.5 * width if scene.source.position == "center" else 0.0
        return cls(width=width, nx=scene.numerics.nx, source_x=source_x)

    @property
    def dx(self) -> float:
        """Cell size ``width / nx`` (m)."""
        return self.width / self.nx

    @property
    def x(self) -> NDArray[np.float64]:
        """Cell centres (m), 0 at the left wall."""
        return (np.arange(self.nx, dtype=np.float64) + 0.5) * self.dx

    @property
    def distance(self) -> NDArray[np.float64]:
        """Distance of each cell centre from the source (m)."""
        return np.asarray(np.abs(self.x - self.source_x), dtype=np.float64)
