"""The analytic steady profile of a scene as a Dataset: the closed form (or the energy-law ODEs) on the cell's grid."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import xarray as xr

from ..io.netcdf import annotate, global_attributes
from ..model.grid import CellGrid
from ..model.steady import SteadyModel, steady_model
from ..scene import OutputSize, check_resources

if TYPE_CHECKING:
    from ..scene import Scene

__all__ = ["steady_dataset", "steady_profile"]


def _select_fields(scene: Scene, fields: dict[str, Any]) -> dict[str, Any]:
    return {name: fields[name] for name in scene.output.variables if name in fields}


def steady_dataset(scene: Scene, grid: CellGrid, model: SteadyModel, fields: dict[str, np.ndarray]) -> xr.Dataset:
    """Dataset of the analytic steady profile (see :func:`heapflow.steady_profile`)."""
    coords = {"x": ("x", grid.x), "distance": ("x", grid.distance)}
    data: dict[str, Any] = {name: ("x", values) for name, values in _select_fields(scene, fields).items()}
    lam_plus, lam_minus = model.eigenvalues
    data.update(
        theta_c=model.theta_c,
        xi_plus=model.xi_plus,
        xi_minus=model.xi_minus,
        eigenvalue_plus_real=lam_plus.real,
        eigenvalue_plus_imag=lam_plus.imag,
        eigenvalue_minus_real=lam_minus.real,
        eigenvalue_minus_imag=lam_minus.imag,
    )
    if model.wavelength is not None:
        data["wavelength"] = model.wavelength
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(global_attributes(scene, f"heapflow analytic steady profile: {scene.name}", "steady_profile"))
    ds.attrs["regime"] = model.regime
    from ..model.validity import validity_attributes  # the energy law's first jump against the cell

    ds.attrs.update(validity_attributes(scene, stacklevel=3, unless_called_from="heapflow.driver"))
    if scene.source.radius > 0:
        ds.attrs["steady_solution"] = (
            f"numerical: solve_ivp DOP853 of the ODEs with a landing zone (funnel radius {scene.source.radius:g} m: "
            "grains bring their energy where they land, docs/model.md); theta_c, eigenvalues and decay lengths "
            "are the far field's"
        )
    elif scene.material.jump_law == "energy":
        ds.attrs["steady_solution"] = (
            "numerical: solve_ivp DOP853 of the ODEs with delta(e) = jump_length + jump_growth * e; "
            "theta_c, eigenvalues and decay lengths are the far field's, with delta(u)"
        )
    else:
        ds.attrs["steady_solution"] = "closed form"
    return annotate(ds)


def steady_profile(scene: Scene) -> xr.Dataset:
    """The steady profile of ``scene`` on its cell, as an xarray Dataset.

    For a point source (``source.radius = 0``) and ``material.jump_law = "constant"`` the
    closed form; for ``"energy"`` the numerical solution of :class:`EnergyJumpModel`; for a
    funnel (``source.radius > 0``) the numerical solution of :class:`FunnelModel`, whose
    grains bring their energy where they land (the attribute ``steady_solution`` says which).

    Variables: ``height`` (m, relative to the surface at the source),
    ``energy`` (m) and ``slope`` (downhill slope away from the source) on ``x``,
    with the coordinate ``distance``; scalars ``theta_c``, ``xi_plus``,
    ``xi_minus``, the eigenvalues' real and imaginary parts, and (complex regime
    only) ``wavelength``.
    """
    values = len(scene.output.variables) + 2  # the fields, x and distance
    check_resources(scene, "steady", OutputSize(scene.numerics.nx, values, "numerics.nx", what="cells"))

    grid = CellGrid.from_scene(scene)
    model = steady_model(scene)
    with np.errstate(all="ignore"):  # an overflow is refused below in one line, not warned about by numpy
        try:
            fields = model.solve(grid.distance)
        except (RuntimeError, ValueError) as exc:  # the numerical profiles' solve_ivp, e.g. at trap_energy = 1e308
            _refuse_extreme(scene, exc)
            raise
        ds = steady_dataset(scene, grid, model, fields)
    _check_finite(scene, ds)
    return ds


#: A key this many decades from a laboratory heap's scale is named when the numerical profile fails.
EXTREME_DECADES = 30.0


def _refuse_extreme(scene: Scene, exc: Exception) -> None:
    """Raise SceneError naming the most extreme key when the solve failed on a scene far from any heap's
    scale (more than :data:`EXTREME_DECADES` from it); return otherwise (the caller re-raises)."""
    from ..model.validity import LAB_SCALE, extreme_key
    from ..scene import SceneError

    key, decades = extreme_key(scene, _PROFILE_KEYS)
    if decades > EXTREME_DECADES:
        raise SceneError(
            key,
            f"got {float(scene.get(key)):g}: the steady profile cannot be computed ({exc}); {key} is the key farthest "
            f"from a laboratory heap's scale, {decades:.0f} decades from {LAB_SCALE[key]:g}; allowed: a value within "
            f"{EXTREME_DECADES:g} decades of it",
        ) from None


#: The scene keys the steady profile is computed from.
_PROFILE_KEYS = (
    "material.trap_energy",
    "material.jump_length",
    "material.gamma",
    "material.restitution",
    "material.jump_growth",
    "source.drop_height",
    "source.radius",
    "cell.width",
)


def _check_finite(scene: Scene, ds: xr.Dataset) -> None:
    """Refuse (SceneError, one line) a steady profile that overflowed float64, naming the scene key
    farthest, in decades, from a laboratory heap's scale: beyond float64 the closed form (a product of
    exponentials and the scene's lengths, docs/model.md) has no digits left to give."""
    from ..model.validity import LAB_SCALE, extreme_key
    from ..scene import SceneError

    for name, var in ds.data_vars.items():
        values = np.asarray(var.values, dtype=float)
        bad = np.flatnonzero(~np.isfinite(values.reshape(-1)))
        if not bad.size:
            continue
        key, decades = extreme_key(scene, _PROFILE_KEYS)
        where = ""
        if var.dims == ("x",):
            where = f" at {float(ds['distance'].values[bad[0]]):.3g} m from the source"
        raise SceneError(
            key,
            f"got {float(scene.get(key)):g}: the steady profile is beyond float64 ({name} "
            f"{values.reshape(-1)[bad[0]]:g}{where}; {key} is the key farthest from a laboratory heap's scale, "
            f"{decades:.0f} decades from {LAB_SCALE[key]:g}); allowed: a value whose profile stays finite",
        )
