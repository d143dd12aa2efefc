"""Helpers shared by the figure scripts (fig1_lead_profiles.py, fig2_xi_vs_z0.py, fig3_glass_profiles.py,
jump_law_xi.py): the Z0 sweeps with their fits, and the profile figure.

Profiles are the model's steady co-moving shapes.  In the quasi-static limit of
the built-in scenes they equal the closed-form profile to 0.2 % of the relief
(docs/model.md), so the sweeps use `heapflow.steady_profile`; the lead Z0 = 5 cm
panel also shows the transient run's steady shape (`heapflow.run`) on top.
Each profile is fitted with the paper's form beyond its dip (`heapflow.fit_profile`).
As in the paper, the profiles' tails are superimposed (shifted to coincide at the
wall) before h(0), the surface next to the source, is read off.

The figures' netCDF and PNG outputs are tracked (they are what docs/ shows), so a rerun must write the
same bytes: they carry no history time stamp and no --out path (the `command` attribute is
`python experiments/<script>.py` with the options that change the content, see `command()`), and
the PNGs are made by the Agg backend at a fixed size and DPI.  After an edit of the code that changes
a number, `git status` shows exactly the outputs that changed.

"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from heapflow import fit_profile, load_scene, steady_profile

Z0_LEAD = np.arange(1.0, 15.0) / 100  # 1 to 14 cm, the paper's range
Z0_GLASS = np.array([0.5, 1.0, 2.0, 3.0, 4.0, 5.0]) / 100
NX_LEAD, NX_GLASS = 400, 800


def title(scene_name: str, words: str) -> str:
    """A figure's title: what it shows in words, then the scene's key parameters but Z0 (which varies)."""
    from heapflow.analysis.plotting import scene_caption

    return f"{words}\n{scene_caption(load_scene(scene_name), leave_out=('source.drop_height',))}"


def parser(doc: str) -> argparse.ArgumentParser:
    out = argparse.ArgumentParser(description=doc.splitlines()[0])
    out.add_argument("--out", type=Path, default=Path(__file__).parent, help="folder for the PNG and netCDF")
    return out


#: text sizes at the saved size (the figures are made to be shown as saved, at DPI)
FONT = {"font.size": 11, "axes.titlesize": 11, "axes.labelsize": 11, "legend.fontsize": 10, "figure.titlesize": 12}
DPI = 150


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(FONT)
    return plt


def colour_map() -> Any:
    """viridis without its pale yellow end (hard to see on white): a sequential map for a family of curves."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    return ListedColormap(colormaps["viridis"](np.linspace(0.0, 0.85, 256)), name="viridis_dark")


def sweep(scene_name: str, z0s: np.ndarray, nx: int, overrides: dict[str, Any] | None = None) -> xr.Dataset:
    """Steady shapes against Z0, tails superimposed at the far wall, with their fits."""
    shapes = []
    for z0 in z0s:
        ds = steady_profile(
            load_scene(scene_name, {**(overrides or {}), "source.drop_height": float(z0), "numerics.nx": nx})
        )
        shapes.append(ds["height"] - float(ds["height"].isel(x=-1)))  # tails superimposed at the wall
    height = xr.concat(
        shapes,
        dim=xr.DataArray(
            z0s, dims="drop_height", name="drop_height", attrs={"units": "m", "long_name": "drop height Z0"}
        ),
    )
    height.attrs = {"units": "m", "long_name": "height relative to the surface at the wall"}
    fit = fit_profile(height, exclude=load_scene(scene_name).source.radius)
    h0 = height.isel(x=int(np.argmin(height["distance"].values)))
    out = xr.Dataset(
        {
            "height": height,
            "h0": h0.drop_vars(["x", "distance"]).assign_attrs(
                units="m", long_name="surface next to the source, tails superimposed"
            ),
        }
    )
    for name in ("theta_c", "xi", "theta_c_stderr", "xi_stderr", "dip_depth", "dip_extent"):
        out[name] = fit[name]
    out.attrs["scene"] = scene_name
    out.attrs["overrides"] = repr(overrides or {})
    out.attrs["command"] = command()
    return out


def command() -> str:
    """The command that made an output, without the folder it was written to: a rerun writes the same bytes
    (no history time stamp, no --out path), so the tracked outputs stay clean when nothing changed."""
    args, skip = [], False
    for arg in sys.argv[1:]:
        if skip or arg.startswith("--out"):
            skip = arg == "--out"
            continue
        args.append(arg)
    return " ".join(["python", f"experiments/{Path(sys.argv[0]).name}", *args])


def report(name: str, data: xr.Dataset) -> str:
    """One line: the fitted theta_c and xi ranges and the straight line through h(0)."""
    slope = np.polyfit(data["drop_height"], data["h0"], 1)
    fit_h0 = np.polyval(slope, data["drop_height"])
    return (
        f"{name}: theta_c {float(data['theta_c'].min()):.4f} .. {float(data['theta_c'].max()):.4f}; "
        f"xi {float(data['xi'].min()) * 100:.3f} .. {float(data['xi'].max()) * 100:.3f} cm; "
        f"h(0) = {slope[0]:.4f} Z0 + {slope[1] * 100:.3f} cm, "
        f"max misfit {float(np.abs(data['h0'] - fit_h0).max()):.2e} m"
    )


def figure_profiles(data: xr.Dataset, title: str, path: Path, extra: xr.DataArray | None = None) -> None:
    """Profiles coloured by Z0 (colour bar) with their fits dotted; beside them, h(0) against Z0."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D

    from heapflow.analysis.fitting import paper_form

    plt = pyplot()
    fig, (ax, side) = plt.subplots(1, 2, figsize=(11, 5.2), width_ratios=[2.3, 1], layout="constrained")
    cmap = colour_map()
    z0s = data["drop_height"].values
    norm = Normalize(z0s.min() * 100, z0s.max() * 100)
    d = data["distance"].values
    keep = d >= 0
    order = np.argsort(d[keep])
    for k, z0 in enumerate(z0s):
        colour = cmap(norm(z0 * 100))
        h = data["height"].isel(drop_height=k).values[keep][order]
        ax.plot(d[keep][order] * 100, h * 100, lw=1.4, color=colour)
        origin = float(data["dip_extent"].isel(drop_height=k))
        x = np.linspace(origin, d.max(), 100)
        # the fitted form, placed by its least-squares amplitude on this profile
        shape = paper_form(
            x - origin, 0.0, float(data["theta_c"].isel(drop_height=k)), float(data["xi"].isel(drop_height=k))
        )
        target = np.interp(x, d[keep][order], h)
        ax.plot(x * 100, (shape + np.mean(target - shape)) * 100, ":", color="k", lw=0.9)
    handles = [
        Line2D([], [], color="0.3", lw=1.4, label="steady profile"),
        Line2D([], [], color="k", ls=":", lw=0.9, label="paper's form fitted beyond the dip"),
    ]
    if extra is not None:
        ax.plot(extra["distance"].values * 100, extra.values * 100, "o", ms=2.5, color="C3")
        handles.append(Line2D([], [], color="C3", marker="o", ms=2.5, ls="", label="transient run, Z₀ = 5 cm"))
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, pad=0.01)
    bar.set_label("drop height Z₀ (cm)")
    ax.set_xlabel("distance from the source (cm)")
    ax.set_ylabel("height, tails superimposed (cm)")
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)
    side.plot(z0s * 100, data["h0"] * 100, "o-", ms=4, color="0.2")
    side.set_xlabel("drop height Z₀ (cm)")
    side.set_ylabel("h(0), surface next to the source (cm)")
    side.set_title("the surface next to the source")
    fig.suptitle(title)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
