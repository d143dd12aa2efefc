"""Figures from heapflow files: every kind heapflow writes (steady profile, run of either engine, sweep).

Matplotlib (a dependency of py-pde) through its object interface: a
:class:`matplotlib.figure.Figure` rendered by the Agg canvas, so figures are made
without a display and the caller's pyplot backend is left as it was.  Figures are
sized to be shown as saved (11 pt text at :data:`DPI`), titled in words with the
scene's key parameters; lengths are shown in cm.

* a run file (``heapflow run``, either engine): the height profiles over time coloured by t
  (a sequential colour map with its colour bar), and the steady shape with the analytic
  profile and the paper's form fitted to it, the fit's values with their standard errors
  in the legend;
* a steady file (``heapflow steady``): the analytic profile with the paper's form fitted;
* a sweep file (``heapflow sweep``): every member's steady shape along x, coloured by the
  first varied key (colour bar), with its analytic profile dashed; one panel per value of
  the other varied keys;
* a calibration file (``heapflow calibrate``, :func:`calibration_figure`): every profile's
  measured points and its fitted model (plus its offset) against the distance from the source,
  coloured by drop height (colour bar), and below them the residuals (over sigma when the fit was
  weighted, in mm otherwise); the free keys' estimates with their standard errors and chi2/dof
  in the title.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
from matplotlib import colormaps, rc_context
from matplotlib.cm import ScalarMappable
from matplotlib.colors import BoundaryNorm, ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..io import open_output, scene_of, write_atomically
from ..io.netcdf import NO_SNAPSHOT
from .fitting import fit_profile, fitted_curve
from .members import is_sweep, member_scene, members, varied
from .steady import steady_profile

__all__ = ["calibration_figure", "figure_of", "plot_file", "plot_fit", "scene_caption"]

DPI = 150
FONT: Any = {"font.size": 11, "axes.titlesize": 11, "axes.labelsize": 11, "legend.fontsize": 10, "figure.titlesize": 12}
#: viridis without its last, pale yellow part, which is hard to see on white
CMAP = ListedColormap(colormaps["viridis"](np.linspace(0.0, 0.85, 256)), name="viridis_dark")
#: at most this many panels in a sweep figure (one per value of the varied keys after the first)
MAX_PANELS = 12

#: short symbols of the scene keys a figure names
SYMBOLS = {
    "material.restitution": "r",
    "material.trap_energy": "u",
    "material.jump_length": "δ",
    "material.gamma": "Γ",
    "source.drop_height": "Z₀",
    "source.flux": "W",
    "source.radius": "funnel radius",
    "cell.width": "width",
    "numerics.nx": "nx",
    "source.funnel": "funnel",
    "source.position": "pour",
}


def _length(value: float) -> str:
    return f"{value * 100:.3g} cm"


def _value(key: str, value: Any, units: str) -> str:
    if units == "m" and isinstance(value, int | float):
        return _length(float(value))
    if units == "m2 s-1" and isinstance(value, int | float):
        return f"{float(value) * 1e4:.3g} cm²/s"
    if isinstance(value, float):
        return f"{value:.3g}" + (f" {units}" if units not in ("", "1") else "")
    return f"{value}" + (f" {units}" if units not in ("", "1") else "")


def _setting(key: str, value: Any, units: str) -> str:
    symbol = SYMBOLS.get(key, key)
    joiner = " " if symbol == "width" else " = "
    return f"{symbol}{joiner}{_value(key, value, units)}"


def scene_caption(scene: Any, leave_out: tuple[str, ...] = ()) -> str:
    """The scene's key parameters in words: r, u, delta, Z0, W, width (and the funnel radius if any)."""
    keys = [
        ("material.restitution", "1"),
        ("material.trap_energy", "m"),
        ("material.jump_length", "m"),
        ("source.drop_height", "m"),
        ("source.flux", "m2 s-1"),
        ("cell.width", "m"),
    ]
    if scene.source.radius > 0:
        keys.append(("source.radius", "m"))
    parts = [_setting(key, scene.get(key), units) for key, units in keys if key not in leave_out]
    parts.append("centre pour" if scene.source.position == "center" else "side pour")
    return ", ".join(parts)


def _engine(scene: Any) -> str:
    return "lattice automaton" if scene.engine == "automaton" else "continuum model"


def _title(scene: Any, what: str) -> str:
    return f"{scene.name}: {what}\n{scene_caption(scene)}"


def _wrap(text: str, fig: Figure) -> str:
    """``text`` wrapped to the figure's width (at the title's 12 pt, about 8 characters an inch)."""
    width = int(fig.get_figwidth() * 8)
    return "\n".join(textwrap.fill(line, width) for line in text.split("\n"))


def _pm(value: float, error: float, scale: float = 1.0, unit: str = "") -> str:
    """``value ± error`` with the error to two significant digits, the value to the same place."""
    value, error = value * scale, error * scale
    suffix = f" {unit}" if unit else ""
    if not (math.isfinite(error) and error > 0):
        return f"{value:.4g}{suffix}"
    if error < 1e-4 * abs(value):  # an exact fit (a closed-form profile): six digits, the error as is
        return f"{value:.6g} ± {error:.1g}{suffix}"
    places = max(0, 1 - math.floor(math.log10(error)))
    return f"{value:.{places}f} ± {error:.{places}f}{suffix}"


def fit_label(fit: xr.Dataset) -> str:
    """The fit's values with their standard errors, for a legend."""
    theta = _pm(float(fit["theta_c"]), float(fit["theta_c_stderr"]))
    xi = _pm(float(fit["xi"]), float(fit["xi_stderr"]), 100, "cm")
    if fit.attrs.get("fit_form") == "oscillating":
        wavelength = _pm(float(fit["wavelength"]), float(fit["wavelength_stderr"]), 100, "cm")
        return f"damped oscillation fitted:\n$\\theta_c$ = {theta}, $\\xi$ = {xi},\n$\\lambda$ = {wavelength}"
    return f"paper's form fitted:\n$\\theta_c$ = {theta}, $\\xi$ = {xi}"


def _analytic_on(scene: Any, x: np.ndarray) -> np.ndarray | None:
    """The analytic steady height of ``scene`` on the positions ``x``, or None when it cannot be made."""
    try:
        ref = steady_profile(scene)
    except Exception:  # a figure without the overlay rather than none
        return None
    return np.interp(x, ref["x"].values, ref["height"].values)


def plot_fit(
    ax: Any,
    profile: xr.DataArray,
    fit: xr.Dataset | None,
    analytic: np.ndarray | None = None,
    analytic_label: str = "analytic profile",
) -> None:
    """The profile against the distance from the source (cm), the analytic profile placed on its mean
    (the comparison of ``analysis.shape_deviation``), and the fitted form beyond the dip."""
    d = profile["distance"].values
    order = np.argsort(d, kind="stable")
    mean = float(profile.mean())
    ax.plot(d[order] * 100, profile.values[order] * 100, "o", ms=3.5, color="C0", label=_short(profile))
    if analytic is not None:
        placed = analytic - analytic.mean() + mean
        ax.plot(d[order] * 100, placed[order] * 100, "-", lw=1.2, color="0.3", label=analytic_label)
    if fit is not None:
        origin = float(fit["fit_origin"])
        x = np.linspace(float(fit["fit_start"]), d.max(), 200)
        model = fitted_curve(fit, x - origin)
        ax.plot(x * 100, model * 100, "--", lw=1.6, color="C3", label=fit_label(fit))
        if float(fit["dip_depth"]) > 0:
            ax.axvline(float(fit["dip_extent"]) * 100, color="0.6", ls=":", label="rim of the central dip")
    ax.set_xlabel("distance from the source (cm)")
    ax.set_ylabel(f"{_short(profile)} (cm)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0, frameon=False)


def _short(profile: xr.DataArray) -> str:
    return str(profile.attrs.get("long_name", profile.name or "height"))


def _profile_of(ds: xr.Dataset) -> xr.DataArray:
    if "steady_shape" in ds:
        return ds["steady_shape"]
    if "height" not in ds:
        raise ValueError("holds neither steady_shape nor height to plot")
    h = ds["height"]
    if "t" in h.dims:
        h = h.isel(t=-1)
        h.attrs = dict(ds["height"].attrs, long_name=f"height at t = {float(ds['t'][-1]):g} s")
    return h


def _fit_or_none(profile: xr.DataArray) -> tuple[xr.Dataset | None, str]:
    try:
        return fit_profile(profile), ""
    except ValueError as exc:
        return None, str(exc)


def _profiles_over_time(fig: Figure, ax: Any, ds: xr.Dataset, snapshots: int) -> None:
    times = ds["t"].values
    picks = np.unique(np.linspace(0, times.size - 1, min(snapshots, times.size)).round().astype(int))
    norm = Normalize(float(times[0]), float(times[-1]) if times[-1] > times[0] else float(times[0]) + 1)
    cmap = CMAP
    for k in picks:
        ax.plot(ds["x"].values * 100, ds["height"].isel(t=k).values * 100, color=cmap(norm(times[k])), lw=1.3)
    ax.set_xlabel(f"{ds['x'].attrs.get('long_name', 'x')} (cm)")
    ax.set_ylabel(f"{ds['height'].attrs.get('long_name', 'height')} (cm)")
    ax.set_title(f"height profiles at {len(picks)} times")
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, pad=0.02)
    bar.set_label("time t (s)")


def _single(ds: xr.Dataset, snapshots: int) -> Figure:
    scene = scene_of(ds)
    has_time = "height" in ds and "t" in ds["height"].dims
    fig = Figure(figsize=(13 if has_time else 8.5, 5.2), layout="constrained")
    axes = fig.subplots(1, 2 if has_time else 1, squeeze=False, width_ratios=[1, 1.25] if has_time else None)[0]
    if has_time:
        _profiles_over_time(fig, axes[0], ds, snapshots)
    profile = _profile_of(ds)
    fit, why = _fit_or_none(profile)
    steady_file = ds.attrs.get("product") == "steady_profile"
    analytic = None if steady_file else _analytic_on(scene, ds["x"].values)
    ax = axes[-1]
    plot_fit(
        ax,
        profile,
        fit,
        analytic,
        "analytic profile (continuum model)" if scene.engine == "automaton" else "analytic profile",
    )
    if fit is None:
        ax.text(0.5, 0.05, f"no fit: {why}", transform=ax.transAxes, ha="center", fontsize=9, wrap=True)
    ax.set_title("" if steady_file else "steady shape against the analytic profile")
    if steady_file:
        what = f"analytic steady profile ({ds.attrs.get('steady_solution', 'closed form').split(':')[0]})"
    elif ds.attrs.get("product") == "translating_state":
        what = f"translating state of the continuum model, solved directly ({ds.attrs['stability'].split(':')[0]})"
    else:
        what = f"run of the {_engine(scene)}"
    fig.suptitle(_wrap(_title(scene, what), fig))
    return fig


def _key_label(v: Any) -> str:
    symbol = SYMBOLS.get(v.key, v.key)
    unit = "cm" if v.units == "m" else ("" if v.units in ("", "1") else v.units)
    return f"{symbol} ({unit})" if unit else symbol


def _sweep(ds: xr.Dataset) -> Figure:
    if "steady_shape" not in ds:
        raise ValueError(f"the sweep holds no steady_shape to plot ({ds.attrs.get('steady_shape', 'none written')})")
    base = scene_of(ds)
    keys = varied(ds)
    # the colour runs along the first numeric key with more than one value (a choice, such as
    # source.funnel, is better told apart in panels); the panels along the others
    numeric_keys = [v for v in keys if len(v.values) > 1 and all(isinstance(x, int | float) for x in v.values)]
    colour = numeric_keys[0] if numeric_keys else keys[0]
    rest = [v for v in keys if v is not colour]
    panels = [dict(zip([v.dim for v in rest], idx, strict=True)) for idx in np.ndindex(*(len(v.values) for v in rest))]
    if len(panels) > MAX_PANELS:
        raise ValueError(
            f"{len(panels)} panels (one per value of {', '.join(v.key for v in rest)}); at most {MAX_PANELS}: "
            "select members with xarray and plot them yourself"
        )
    ncols = min(len(panels), 3)
    nrows = math.ceil(len(panels) / ncols)
    fig = Figure(figsize=(max(4.6 * ncols + 2.6, 8.5), 3.9 * nrows + 1.3), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True)
    numeric = all(isinstance(v, int | float) for v in colour.values)
    cmap = CMAP
    scale = 100 if colour.units == "m" else 1
    n = len(colour.values)
    if numeric and n > 1:
        vals = np.asarray(colour.values, dtype=float) * scale
        norm: Normalize = Normalize(float(vals.min()), float(vals.max()))
        position = list(vals)
    else:  # a choice, or a single value: one colour per position, ticks labelled with the values
        norm = BoundaryNorm(np.arange(n + 1) - 0.5, cmap.N)
        position = list(range(n))
    x = ds["x"].values * 100
    all_members = list(members(ds))
    missing = 0
    for p, where in enumerate(panels):
        ax = axes.flat[p]
        for index in all_members:
            if any(index[d] != k for d, k in where.items()):
                continue
            shape = ds["steady_shape"].isel(index).values
            if not np.all(np.isfinite(shape)):
                missing += 1  # a member not done, or without a steady shape (a buried funnel, say)
                continue
            c = cmap(norm(position[index[colour.dim]]))
            ax.plot(x, shape * 100, color=c, lw=1.5)
            analytic = _analytic_on(member_scene(ds, base, index), ds["x"].values)
            if analytic is not None:
                ax.plot(x, (analytic - analytic.mean()) * 100, color=c, lw=1.0, ls=(0, (3, 2)))
        if not ax.lines:
            ax.text(0.5, 0.5, "no steady shape", transform=ax.transAxes, ha="center", va="center", color="0.4")
        if rest:
            ax.set_title(", ".join(_setting(v.key, v.values[where[v.dim]], v.units) for v in rest))
        ax.set_xlabel(f"{ds['x'].attrs.get('long_name', 'x')} (cm)")
        ax.set_ylabel(f"{ds['steady_shape'].attrs.get('long_name', 'steady shape')} (cm)")
        ax.label_outer()
    for k, ax in enumerate(list(axes.flat)[len(panels) :], start=len(panels)):
        ax.set_visible(False)
        above = axes.flat[k - ncols]  # the panel above an empty slot shows the x axis
        above.xaxis.set_tick_params(labelbottom=True)
        above.set_xlabel(f"{ds['x'].attrs.get('long_name', 'x')} (cm)")
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=axes, pad=0.02, aspect=30)
    bar.set_label(_key_label(colour))
    if not (numeric and n > 1):
        labels = [f"{v * scale:g}" if numeric else str(v) for v in colour.values]  # the unit is in the bar's label
        bar.set_ticks(range(n), labels=labels)
    handles = [
        Line2D([], [], color="0.3", lw=1.5, label="steady shape of the run"),
        Line2D([], [], color="0.3", lw=1.0, ls=(0, (3, 2)), label="analytic profile"),
    ]
    if missing:
        handles.append(Line2D([], [], ls="", label=f"{missing} of {len(all_members)} members without a steady shape"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)
    counts = " × ".join(
        f"{len(v.values)} values of {SYMBOLS.get(v.key, v.key)}"
        if len(v.values) > 1
        else _setting(v.key, v.values[0], v.units)
        for v in keys
    )
    fig.suptitle(
        _wrap(
            f"{base.name}: steady shapes of the {_engine(base)}, {counts}\n"
            + scene_caption(base, tuple(v.key for v in keys)),
            fig,
        )
    )
    return fig


def _ragged(ds: xr.Dataset) -> list[slice]:
    """The points of each profile of a calibration file: the CF contiguous ragged array on ``point``
    whose counts are ``profile_points``."""
    counts = np.asarray(ds["profile_points"].values, dtype=int)
    ends = np.cumsum(counts)
    if ends.size and ends[-1] != ds.sizes["point"]:
        raise ValueError(f"profile_points sum to {ends[-1]}, not the file's {ds.sizes['point']} points")
    return [slice(int(e - c), int(e)) for c, e in zip(counts, ends, strict=True)]


def _profile_colour_key(ds: xr.Dataset) -> xr.DataArray | None:
    """The per-profile scene key the profiles are coloured by: the drop height if it varies, else the
    first other numeric scene key that does; None when none varies."""
    keyed = [ds[name] for name in ds.data_vars if ds[name].dims == ("profile",) and "scene_key" in ds[name].attrs]
    keyed.sort(key=lambda v: v.attrs["scene_key"] != "source.drop_height")
    for var in keyed:
        values = np.asarray(var.values)
        if values.dtype.kind in "fiu" and np.unique(values).size > 1:
            return var
    return None


def _estimate_text(ds: xr.Dataset) -> str:
    """The free keys' estimates with their standard errors, and theta_c: ``r = 0.5005 ± 0.0008, ...``."""
    parts = []
    for key in str(ds.attrs.get("free_keys", "")).split(", "):
        name = key.rsplit(".", 1)[-1]
        if not key or name not in ds:
            continue
        units = str(ds[name].attrs.get("units", "1"))
        value, error = float(ds[name]), float(ds.get(f"{name}_stderr", np.nan))
        scale, unit = (1000.0, "mm") if units == "m" else (1.0, "" if units in ("", "1") else units)
        parts.append(f"{SYMBOLS.get(key, name)} = {_pm(value, error, scale, unit)}")
    return ", ".join(parts)


def _misfit_text(ds: xr.Dataset, weighted: bool) -> str:
    dof = int(ds["dof"])
    theta = f"θc = {_pm(float(ds['theta_c']), float(ds['theta_c_stderr']))} (derived); " if "theta_c" in ds else ""
    if weighted:
        return f"{theta}χ²/dof = {float(ds['misfit']):.3g} ({dof} dof)"
    return f"{theta}unweighted: rms residual √(χ²/dof) = {math.sqrt(float(ds['misfit'])) * 1000:.3g} mm ({dof} dof)"


def calibration_figure(ds: xr.Dataset) -> Figure:
    """The figure of a calibration (``heapflow calibrate -o``, :func:`heapflow.calibrate`): above, each
    profile's measured heights (points) and its fitted model plus offset (line) against the distance
    from the source, in cm, coloured by drop height; below, the residuals, over each point's sigma when
    the fit was weighted (``height_sigma`` in the file) and in mm otherwise.

    Every profile's artists carry a ``gid``: ``data k``, ``model k``, ``residual k`` (k its index on
    ``profile``), each drawn in the order of increasing distance."""
    with rc_context(FONT):
        scene = scene_of(ds)
        pieces = _ragged(ds)
        weighted = "height_sigma" in ds
        colour = _profile_colour_key(ds)
        what = "colour: drop height" if colour is not None and colour.attrs["scene_key"] == "source.drop_height" else ""
        fig = Figure(figsize=(9.5, 7.6), layout="constrained")
        top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[2.3, 1])
        distance = ds["distance"].values
        height = ds["height"].values
        model = ds["model_height"].values
        residual = ds["residual"].values / ds["height_sigma"].values if weighted else ds["residual"].values * 1000
        n = len(pieces)
        if colour is not None:
            scale = 100.0 if colour.attrs.get("units") == "m" else 1.0
            values = np.asarray(colour.values, dtype=float) * scale
            norm = Normalize(float(values.min()), float(values.max()))
            colours = [CMAP(norm(v)) for v in values]
        else:
            colours = [CMAP(k / max(n - 1, 1)) for k in range(n)]
        many = max((p.stop - p.start for p in pieces), default=0) > 150  # a photograph's ~500 columns
        ms, lw = (2.6, 0.7) if many else (4.0, 1.0)
        for k, (where, c) in enumerate(zip(pieces, colours, strict=True)):
            order = np.argsort(distance[where], kind="stable")
            d = distance[where][order] * 100
            top.plot(d, height[where][order] * 100, "o", ms=ms, mew=0, color=c, gid=f"data {k}")
            top.plot(d, model[where][order] * 100, "-", lw=lw, color="black", gid=f"model {k}", zorder=3)
            bottom.plot(d, residual[where][order], "o", ms=ms * 0.7, mew=0, color=c, alpha=0.8, gid=f"residual {k}")
        top.set_ylabel("height (cm)")
        top.set_title("measured heights and the fitted model (each profile with its own vertical offset)")
        handles = [
            Line2D(
                [],
                [],
                ls="",
                marker="o",
                ms=5,
                mew=0,
                color=CMAP(0.5),
                label=f"measured ({what})" if what else "measured",
            ),
            Line2D([], [], color="black", lw=1.0, label="fitted model + offset"),
        ]
        top.legend(handles=handles, loc="best", frameon=False)
        bottom.axhline(0.0, color="0.3", lw=0.8)
        if weighted:
            for level in (-2.0, 2.0):
                bottom.axhline(level, color="0.5", lw=0.8, ls=":")
            bottom.set_ylabel("residual / σ")
            bottom.set_title("residuals, measured minus fitted, over each point's σ (dotted: ±2)")
        else:
            bottom.set_ylabel("residual (mm)")
            bottom.set_title("residuals, measured minus fitted (unweighted fit)")
        bottom.set_xlabel(f"{ds['distance'].attrs.get('long_name', 'distance from the source')} (cm)")
        if colour is not None:
            bar = fig.colorbar(ScalarMappable(norm, CMAP), ax=[top, bottom], pad=0.02, aspect=35)
            key = colour.attrs["scene_key"]
            unit = "cm" if colour.attrs.get("units") == "m" else str(colour.attrs.get("units", ""))
            name = f"drop height {SYMBOLS[key]}" if key == "source.drop_height" else key
            bar.set_label(f"{name} ({unit})" if unit not in ("", "1") else name)
        model_name = ds.attrs.get("calibration_model", "steady")
        points = int(ds.sizes["point"])
        caption = scene_caption(scene, (*str(ds.attrs.get("free_keys", "")).split(", "), "source.drop_height"))
        fig.suptitle(
            _wrap(
                f"{scene.name}: the {model_name} model calibrated to {n} profiles ({points} points)\n"
                f"{_estimate_text(ds)}\n{_misfit_text(ds, weighted)}\nfixed: {caption}",
                fig,
            )
        )
    return fig


def figure_of(ds: xr.Dataset, snapshots: int = 10) -> Figure:
    """The figure of a heapflow Dataset of any kind (see the module's doc); ValueError for one it cannot draw."""
    with rc_context(FONT):
        if is_sweep(ds):
            return _sweep(ds)
        if ds.attrs.get("product") == "calibration":
            return calibration_figure(ds)
        if ds.attrs.get("product") == "fit":
            raise ValueError(f"a fit (heapflow fit -o); plot the file it fitted, {ds.attrs.get('fitted_file', '?')}")
        if "height" not in ds and "steady_shape" not in ds:
            raise ValueError("holds neither steady_shape nor height to plot")
        if "t" in ds.dims and ds.sizes["t"] == 0:
            raise ValueError(f"{NO_SNAPSHOT}; nothing to plot")
        return _single(ds, snapshots)


def plot_file(path: str | Path, out: str | Path, snapshots: int = 10) -> Path:
    """Write the PNG of a heapflow file (:func:`figure_of`) at :data:`DPI`, atomically (``heapflow plot``
    checks first that ``out`` is not there, or ``--overwrite``, and is not the file plotted)."""
    with open_output(path) as ds:
        ds = ds.load()
    fig = figure_of(ds, snapshots)

    def save(tmp: Path) -> None:
        with rc_context(FONT):
            fig.savefig(tmp, dpi=DPI, format="png")

    return write_atomically(out, save)  # complete or not at all; a link at ``out`` is replaced, not followed
