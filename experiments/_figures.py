"""Helpers shared by the figure scripts (fig1_lead_profiles.py, fig2_xi_vs_z0.py, fig3_glass_profiles.py,
jump_law_xi.py): the Z0 sweeps with their fits, and the profile figure.

Profiles are the model's steady co-moving shapes.  In the quasi-static limit of
the built-in scenes they equal the closed-form profile to 0.2 % of the relief
(docs/model.md), so the sweeps use `heapflow.steady_profile`; the lead Z0 = 5 cm
panel also shows the transient run's steady shape (`heapflow.run`) on top.
Each profile is fitted with the paper's form beyond its dip (`heapflow.fit_profile`).
As in the paper, the profiles' tails are superimposed (shifted to coincide at the
wall) before h(0), the surface next to the source, is read off.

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
TITLE_LEAD = "lead beads, centre pour (model: r = 0.5, Gamma = 0.1, u = 0.108 cm, delta = 0.2 cm)"
TITLE_GLASS = "glass beads, side pour (model: r = 0.7, Gamma = 0.01, u = 0.026 cm, delta = 0.025 cm)"


def parser(doc: str) -> argparse.ArgumentParser:
    out = argparse.ArgumentParser(description=doc.splitlines()[0])
    out.add_argument("--out", type=Path, default=Path(__file__).parent, help="folder for the PNG and netCDF")
    return out


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
    out.attrs["command"] = "python " + " ".join(sys.argv)
    return out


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
    from heapflow.analysis.fitting import paper_form

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    d = data["distance"].values
    side = d >= 0
    order = np.argsort(d[side])
    for k, z0 in enumerate(data["drop_height"].values):
        h = data["height"].isel(drop_height=k).values[side][order]
        ax.plot(d[side][order] * 100, h * 100, lw=1, label=f"Z0 = {z0 * 100:g} cm")
        origin = float(data["dip_extent"].isel(drop_height=k))
        x = np.linspace(origin, d.max(), 100)
        # the fitted form, placed by its least-squares amplitude on this profile
        shape = paper_form(
            x - origin, 0.0, float(data["theta_c"].isel(drop_height=k)), float(data["xi"].isel(drop_height=k))
        )
        target = np.interp(x, d[side][order], h)
        ax.plot(x * 100, (shape + np.mean(target - shape)) * 100, "k:", lw=0.8)
    if extra is not None:
        ax.plot(
            extra["distance"].values * 100, extra.values * 100, ".", ms=2, color="k", label="transient run, Z0 = 5 cm"
        )
    ax.set_xlabel("distance from the source (cm)")
    ax.set_ylabel("height, tails superimposed (cm)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    inset = ax.inset_axes([0.68, 0.62, 0.3, 0.33])
    inset.plot(data["drop_height"] * 100, data["h0"] * 100, "o-", ms=3)
    inset.set_xlabel("Z0 (cm)", fontsize=7)
    inset.set_ylabel("h(0) (cm)", fontsize=7)
    inset.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
