"""Where the continuum model stops meaning anything: the energy law's first jump against the cell.

The continuum equations (docs/model.md) expand a grain's jump to first order,
``f(x + delta) ~ f(x) + delta f'(x)``.  The expansion needs a jump short against every length
the profile varies over.  With ``material.jump_law = "energy"`` the jump grows with the energy,
``delta(e) = jump_length + jump_growth * max(e, 0)``, and the longest jump is the first one, at
the impact energy ``e0 = Z0``: at ``jump_growth = 1``, ``Z0 = 14 cm`` (lead beads) it is 14.2 cm,
longer than the 10 cm from the source to the wall.  :func:`jump_law_validity` says so; it refuses
nothing (the equations can still be solved), it only returns the one-line warning that the run,
the steady profile and their files carry.

The bound, :data:`MAX_JUMP_FRACTION` = 1/10 of the distance L from the source to the far wall
(half the width for a centre pour, the width for a side pour):

* the profile cannot vary over more than L, so a first jump delta(Z0) <= L / 10 leaves the
  grain at least ten jumps of its largest size to cross the cell; the first neglected term of
  the expansion, ``delta^2 f'' / 2``, is then at most about ``delta / (2 L)`` = 5 % of the kept one
  for a profile curved on the scale L;
* beyond it the energy law's own relaxation region (where e falls from Z0, of length about
  ``jump_growth * Z0 / (1 - r)``, docs/paper-claims.md) is covered by a handful of jumps and
  reaches the wall, and the heap the model describes is one the grains jump over.

It is a necessary condition, not a sufficient one: near the source the energy relaxes over
about ``delta(Z0) / (1 - r)``, a few first jumps, whatever the cell.
"""

from __future__ import annotations

import sys
import warnings
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..scene import Scene

__all__ = [
    "MAX_JUMP_FRACTION",
    "ModelValidityWarning",
    "first_jump",
    "jump_law_validity",
    "validity_attributes",
    "wall_distance",
]

#: The longest first jump the continuum expansion is trusted with, as a fraction of the distance
#: from the source to the far wall (see the module's docstring for why 1/10).
MAX_JUMP_FRACTION = 0.1


class ModelValidityWarning(UserWarning):
    """A scene outside the range where the continuum model is meaningful (it still runs)."""


def first_jump(scene: Scene) -> float:
    """The jump length (m) of a grain at the impact energy ``e0 = Z0``: the longest jump of the run."""
    m = scene.material
    if m.jump_law != "energy":
        return float(m.jump_length)
    return float(m.jump_length + m.jump_growth * max(scene.source.drop_height, 0.0))


def wall_distance(scene: Scene) -> float:
    """Distance (m) from the source to the far wall: half the width for a centre pour, the width for a side pour."""
    width = float(scene.cell.width)
    return width / 2 if scene.source.position == "center" else width


def jump_law_validity(scene: Scene) -> str | None:
    """One line saying that the energy law's first jump is too long for the cell, or None.

    Only ``material.jump_law = "energy"`` is judged (a constant jump is a material property the
    scene validates elsewhere); the warning gives delta(Z0), the distance to the wall, their ratio
    and the bound :data:`MAX_JUMP_FRACTION`.
    """
    if scene.material.jump_law != "energy":
        return None
    jump, reach = first_jump(scene), wall_distance(scene)
    ratio = jump / reach
    if ratio <= MAX_JUMP_FRACTION:
        return None
    where = "half the cell width" if scene.source.position == "center" else "the cell width"
    return (
        f"energy jump law outside its validity: the first jump delta(Z0) = jump_length + jump_growth * Z0 "
        f"= {100 * jump:.3g} cm is {ratio:.3g} of the {100 * reach:.3g} cm from the source to the wall "
        f"({where}), above the {MAX_JUMP_FRACTION:g} the continuum expansion needs"
    )


def validity_attributes(scene: Scene, stacklevel: int = 2, unless_called_from: str | None = None) -> dict[str, str]:
    """``{"warnings": text}`` for a file's global attributes when :func:`jump_law_validity` objects
    (issuing the text as a :class:`ModelValidityWarning` too), else ``{}``.

    ``stacklevel`` counts from the caller of this function, as for :func:`warnings.warn`.  With
    ``unless_called_from`` (a module's name) the warning is left out, the attribute kept, when a
    function of that module is on the call stack: a run, which has warned already, computes the
    steady profile of its own scene.
    """
    text = jump_law_validity(scene)
    if text is None:
        return {}
    if unless_called_from is None or not _on_stack(unless_called_from):
        warnings.warn(text, ModelValidityWarning, stacklevel=stacklevel + 1)
    return {"warnings": text}


def _on_stack(module: str) -> bool:
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_globals.get("__name__") == module:
            return True
        frame = frame.f_back  # type: ignore[assignment]
    return False
